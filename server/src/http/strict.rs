//! A deserializer adapter that reads request bodies as strictly as the OpenAPI schemas describe
//! them. serde's derived structs also accept their fields as a JSON array in order
//! (`[0, 0, 4000, 3000]` for a domain), and a fixed-size array with extra elements only fails
//! later, as a syntax error ("trailing characters"); through [`Strict`] the first is refused as
//! the wrong type and the second as the wrong length, both at the JSON path of the value.
//!
//! [`Strict`] wraps every nested deserializer, visitor and access in turn, so it composes with
//! `serde_path_to_error` (which wraps it) and reaches every value of the body.

use std::fmt;

use serde::de::{
    self, DeserializeSeed, Deserializer, EnumAccess, IgnoredAny, MapAccess, SeqAccess, Unexpected,
    VariantAccess, Visitor,
};

/// A deserializer that refuses a sequence for a struct and an over-long sequence for a tuple.
pub struct Strict<D>(pub D);

/// What a wrapped visitor must enforce on a sequence.
#[derive(Clone, Copy)]
enum Shape {
    Any,
    /// A struct: no sequence at all.
    Struct,
    /// A tuple or a fixed-size array: no more elements than this.
    Tuple(usize),
}

struct Wrap<V> {
    inner: V,
    shape: Shape,
}

fn wrap<V>(inner: V) -> Wrap<V> {
    Wrap {
        inner,
        shape: Shape::Any,
    }
}

macro_rules! forward {
    ($($method:ident),* $(,)?) => {$(
        fn $method<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, D::Error> {
            self.0.$method(wrap(visitor))
        }
    )*};
}

impl<'de, D: Deserializer<'de>> Deserializer<'de> for Strict<D> {
    type Error = D::Error;

    forward!(
        deserialize_any,
        deserialize_bool,
        deserialize_i8,
        deserialize_i16,
        deserialize_i32,
        deserialize_i64,
        deserialize_i128,
        deserialize_u8,
        deserialize_u16,
        deserialize_u32,
        deserialize_u64,
        deserialize_u128,
        deserialize_f32,
        deserialize_f64,
        deserialize_char,
        deserialize_str,
        deserialize_string,
        deserialize_bytes,
        deserialize_byte_buf,
        deserialize_option,
        deserialize_unit,
        deserialize_seq,
        deserialize_map,
        deserialize_identifier,
        deserialize_ignored_any,
    );

    fn deserialize_unit_struct<V: Visitor<'de>>(
        self,
        name: &'static str,
        visitor: V,
    ) -> Result<V::Value, D::Error> {
        self.0.deserialize_unit_struct(name, wrap(visitor))
    }

    fn deserialize_newtype_struct<V: Visitor<'de>>(
        self,
        name: &'static str,
        visitor: V,
    ) -> Result<V::Value, D::Error> {
        self.0.deserialize_newtype_struct(name, wrap(visitor))
    }

    fn deserialize_tuple<V: Visitor<'de>>(
        self,
        len: usize,
        visitor: V,
    ) -> Result<V::Value, D::Error> {
        let shape = Shape::Tuple(len);
        self.0.deserialize_tuple(
            len,
            Wrap {
                inner: visitor,
                shape,
            },
        )
    }

    fn deserialize_tuple_struct<V: Visitor<'de>>(
        self,
        name: &'static str,
        len: usize,
        visitor: V,
    ) -> Result<V::Value, D::Error> {
        let shape = Shape::Tuple(len);
        self.0.deserialize_tuple_struct(
            name,
            len,
            Wrap {
                inner: visitor,
                shape,
            },
        )
    }

    fn deserialize_struct<V: Visitor<'de>>(
        self,
        name: &'static str,
        fields: &'static [&'static str],
        visitor: V,
    ) -> Result<V::Value, D::Error> {
        let shape = Shape::Struct;
        self.0.deserialize_struct(
            name,
            fields,
            Wrap {
                inner: visitor,
                shape,
            },
        )
    }

    fn deserialize_enum<V: Visitor<'de>>(
        self,
        name: &'static str,
        variants: &'static [&'static str],
        visitor: V,
    ) -> Result<V::Value, D::Error> {
        self.0.deserialize_enum(name, variants, wrap(visitor))
    }

    fn is_human_readable(&self) -> bool {
        self.0.is_human_readable()
    }
}

macro_rules! visit {
    ($($method:ident: $ty:ty),* $(,)?) => {$(
        fn $method<E: de::Error>(self, v: $ty) -> Result<V::Value, E> {
            self.inner.$method(v)
        }
    )*};
}

impl<'de, V: Visitor<'de>> Visitor<'de> for Wrap<V> {
    type Value = V::Value;

    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        self.inner.expecting(f)
    }

    visit!(
        visit_bool: bool,
        visit_i8: i8,
        visit_i16: i16,
        visit_i32: i32,
        visit_i64: i64,
        visit_i128: i128,
        visit_u8: u8,
        visit_u16: u16,
        visit_u32: u32,
        visit_u64: u64,
        visit_u128: u128,
        visit_f32: f32,
        visit_f64: f64,
        visit_char: char,
        visit_str: &str,
        visit_borrowed_str: &'de str,
        visit_string: String,
        visit_bytes: &[u8],
        visit_borrowed_bytes: &'de [u8],
        visit_byte_buf: Vec<u8>,
    );

    fn visit_none<E: de::Error>(self) -> Result<V::Value, E> {
        self.inner.visit_none()
    }

    fn visit_unit<E: de::Error>(self) -> Result<V::Value, E> {
        self.inner.visit_unit()
    }

    fn visit_some<D: Deserializer<'de>>(self, d: D) -> Result<V::Value, D::Error> {
        self.inner.visit_some(Strict(d))
    }

    fn visit_newtype_struct<D: Deserializer<'de>>(self, d: D) -> Result<V::Value, D::Error> {
        self.inner.visit_newtype_struct(Strict(d))
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<V::Value, A::Error> {
        match self.shape {
            Shape::Struct => Err(de::Error::invalid_type(Unexpected::Seq, &self)),
            Shape::Any => self.inner.visit_seq(StrictSeq(seq)),
            Shape::Tuple(len) => {
                let value = self.inner.visit_seq(StrictSeq(&mut seq))?;
                if seq.next_element::<IgnoredAny>()?.is_some() {
                    return Err(de::Error::custom(format!(
                        "invalid length: more than {len} elements, expected {len}"
                    )));
                }
                Ok(value)
            }
        }
    }

    fn visit_map<A: MapAccess<'de>>(self, map: A) -> Result<V::Value, A::Error> {
        self.inner.visit_map(StrictMap(map))
    }

    fn visit_enum<A: EnumAccess<'de>>(self, data: A) -> Result<V::Value, A::Error> {
        self.inner.visit_enum(StrictEnum(data))
    }
}

struct StrictSeed<S>(S);

impl<'de, S: DeserializeSeed<'de>> DeserializeSeed<'de> for StrictSeed<S> {
    type Value = S::Value;

    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<S::Value, D::Error> {
        self.0.deserialize(Strict(d))
    }
}

struct StrictSeq<A>(A);

impl<'de, A: SeqAccess<'de>> SeqAccess<'de> for StrictSeq<A> {
    type Error = A::Error;

    fn next_element_seed<T: DeserializeSeed<'de>>(
        &mut self,
        seed: T,
    ) -> Result<Option<T::Value>, A::Error> {
        self.0.next_element_seed(StrictSeed(seed))
    }

    fn size_hint(&self) -> Option<usize> {
        self.0.size_hint()
    }
}

struct StrictMap<A>(A);

impl<'de, A: MapAccess<'de>> MapAccess<'de> for StrictMap<A> {
    type Error = A::Error;

    fn next_key_seed<K: DeserializeSeed<'de>>(
        &mut self,
        seed: K,
    ) -> Result<Option<K::Value>, A::Error> {
        self.0.next_key_seed(StrictSeed(seed))
    }

    fn next_value_seed<T: DeserializeSeed<'de>>(&mut self, seed: T) -> Result<T::Value, A::Error> {
        self.0.next_value_seed(StrictSeed(seed))
    }

    fn size_hint(&self) -> Option<usize> {
        self.0.size_hint()
    }
}

struct StrictEnum<A>(A);

impl<'de, A: EnumAccess<'de>> EnumAccess<'de> for StrictEnum<A> {
    type Error = A::Error;
    type Variant = StrictVariant<A::Variant>;

    fn variant_seed<T: DeserializeSeed<'de>>(
        self,
        seed: T,
    ) -> Result<(T::Value, Self::Variant), A::Error> {
        let (value, variant) = self.0.variant_seed(StrictSeed(seed))?;
        Ok((value, StrictVariant(variant)))
    }
}

struct StrictVariant<A>(A);

impl<'de, A: VariantAccess<'de>> VariantAccess<'de> for StrictVariant<A> {
    type Error = A::Error;

    fn unit_variant(self) -> Result<(), A::Error> {
        self.0.unit_variant()
    }

    fn newtype_variant_seed<T: DeserializeSeed<'de>>(self, seed: T) -> Result<T::Value, A::Error> {
        self.0.newtype_variant_seed(StrictSeed(seed))
    }

    fn tuple_variant<V: Visitor<'de>>(self, len: usize, visitor: V) -> Result<V::Value, A::Error> {
        let shape = Shape::Tuple(len);
        self.0.tuple_variant(
            len,
            Wrap {
                inner: visitor,
                shape,
            },
        )
    }

    fn struct_variant<V: Visitor<'de>>(
        self,
        fields: &'static [&'static str],
        visitor: V,
    ) -> Result<V::Value, A::Error> {
        let shape = Shape::Struct;
        self.0.struct_variant(
            fields,
            Wrap {
                inner: visitor,
                shape,
            },
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    #[derive(Debug, Deserialize, PartialEq)]
    struct Point {
        x: f64,
        y: f64,
    }

    #[derive(Debug, Deserialize, PartialEq)]
    struct Body {
        at: Point,
        pair: [f64; 2],
        #[serde(default)]
        maybe: Option<Point>,
        list: Vec<Point>,
    }

    type PathError = serde_path_to_error::Error<serde_json::Error>;

    fn strict<T: for<'de> Deserialize<'de>>(text: &str) -> Result<T, PathError> {
        let mut de = serde_json::Deserializer::from_str(text);
        serde_path_to_error::deserialize(Strict(&mut de))
    }

    /// "path: what", with the path even at the root (the error's own Display leaves "." out).
    fn at_path(e: &PathError) -> String {
        format!("{}: {}", e.path(), e.inner())
    }

    #[test]
    fn objects_pass_and_arrays_for_structs_are_refused_at_their_path() {
        let ok = r#"{"at": {"x": 1, "y": 2}, "pair": [3, 4], "maybe": {"x": 5, "y": 6},
                     "list": [{"x": 7, "y": 8}]}"#;
        let body: Body = strict(ok).unwrap();
        assert_eq!(body.list, vec![Point { x: 7.0, y: 8.0 }]);
        // serde_json alone takes the sequence form.
        assert!(serde_json::from_str::<Point>("[1, 2]").is_ok());
        for (text, path) in [
            ("[1, 2]", "."),
            (r#"{"at": [1, 2], "pair": [3, 4], "list": []}"#, "at"),
            (
                r#"{"at": {"x": 1, "y": 2}, "pair": [3, 4], "maybe": [1, 2], "list": []}"#,
                "maybe",
            ),
            (
                r#"{"at": {"x": 1, "y": 2}, "pair": [3, 4], "list": [{"x": 1, "y": 2}, [1, 2]]}"#,
                "list[1]",
            ),
        ] {
            let e = at_path(&strict::<Body>(text).expect_err(text));
            assert!(
                e.starts_with(&format!("{path}: invalid type: sequence")),
                "{e}"
            );
        }
    }

    #[test]
    fn over_long_fixed_arrays_are_refused_at_their_path() {
        let e = at_path(
            &strict::<Body>(r#"{"at": {"x": 1, "y": 2}, "pair": [3, 4, 5], "list": []}"#)
                .unwrap_err(),
        );
        assert!(e.starts_with("pair: invalid length"), "{e}");
        let e = at_path(
            &strict::<Body>(r#"{"at": {"x": 1, "y": 2}, "pair": [3], "list": []}"#).unwrap_err(),
        );
        assert!(e.starts_with("pair: invalid length 1"), "{e}");
    }
}
