//! Wind fields of the simulated world: a trait for "the true wind at (t, x, y)", CF-convention
//! netCDF-3 wind files read into a gridded dataset, and the placement that maps a stretch of such a
//! dataset onto a mission's domain and clock.

use std::path::Path;

use clarity_server::model::grid::{Domain, Grid};
use netcdf3::{DataVector, FileReader};

/// What was wrong with a wind file or its placement.
#[derive(Debug, thiserror::Error)]
pub enum WindError {
    #[error("{path}: cannot read as netCDF-3: {reason}")]
    Read { path: String, reason: String },
    #[error("no {what} found (looked for {looked_for})")]
    Missing {
        what: &'static str,
        looked_for: &'static str,
    },
    #[error("variable {var}: dimensions {dims:?}, expected (time, lat, lon) or (time, y, x)")]
    Dimensions { var: String, dims: Vec<String> },
    #[error("variable {var}: units {units:?} are not {expected}")]
    Units {
        var: String,
        units: String,
        expected: &'static str,
    },
    #[error(
        "variable {var}: missing value at flat index {index} (value {value}); fill gaps before use"
    )]
    MissingValue {
        var: String,
        index: usize,
        value: f64,
    },
    #[error("coordinate {coord} must be strictly increasing with at least 2 values")]
    NotMonotonic { coord: String },
    #[error("{field} must be finite and > 0, got {value}")]
    NotPositive { field: &'static str, value: f64 },
    #[error(
        "the placement does not fit the data: mission {what} [{lo}, {hi}] lies outside the data's [{data_lo}, {data_hi}]"
    )]
    OutsideData {
        what: &'static str,
        lo: f64,
        hi: f64,
        data_lo: f64,
        data_hi: f64,
    },
}

/// The true wind (u eastward, v northward, m/s) at mission time t (s) and mission position (m).
pub trait WindField: Send + Sync {
    fn wind(&self, t: f64, p: [f64; 2]) -> [f64; 2];

    /// The truth map of each component on `grid` at time t, into `u` and `v` (grid order).
    fn truth_map(&self, t: f64, grid: &Grid, u: &mut [f64], v: &mut [f64]) {
        for ((p, u), v) in grid.points().iter().zip(u.iter_mut()).zip(v.iter_mut()) {
            [*u, *v] = self.wind(t, *p);
        }
    }
}

/// Earth radius (m) of the equirectangular projection of geographic datasets.
const EARTH_RADIUS_M: f64 = 6_371_000.0;

/// A wind dataset on a regular (time, y, x) grid, with x and y in metres.
#[derive(Debug, Clone)]
pub struct WindDataset {
    /// Seconds since the dataset's time origin.
    pub times: Vec<f64>,
    /// Cell coordinates in metres (geographic data: equirectangular about the centre latitude).
    pub x: Vec<f64>,
    pub y: Vec<f64>,
    /// u and v in m/s, indexed [t][y][x], flat.
    pub u: Vec<f32>,
    pub v: Vec<f32>,
    /// Where the numbers came from, for logs and the dashboard.
    pub description: String,
}

/// Names a CF wind file may use, in order of preference.
const U_NAMES: &[&str] = &["u", "U", "uwnd", "u10", "ua"];
const V_NAMES: &[&str] = &["v", "V", "vwnd", "v10", "va"];

impl WindDataset {
    /// Reads a CF-convention netCDF-3 file with (time, lat, lon) or (time, y, x) wind variables,
    /// found by `standard_name` eastward_wind / northward_wind or by name (u, v, …). Units must be a
    /// speed (m/s or knots); any `_FillValue` / `missing_value` / NaN in the data is refused.
    ///
    /// The shipped dataset ([`blizzard_1996_path`]) is built into the binary: where that path does
    /// not exist (a binary installed or copied away from the source tree), its built-in copy is
    /// read instead.
    pub fn open(path: impl AsRef<Path>) -> Result<Self, WindError> {
        let path = path.as_ref();
        Self::read(path, path == blizzard_1996_path() && !path.exists())
    }

    /// Reads `path`, or with `built_in` the built-in copy of the shipped dataset under its name.
    fn read(path: &Path, built_in: bool) -> Result<Self, WindError> {
        if !built_in {
            check_signature(path)?;
        }
        let read_err = |e: netcdf3::error::ReadError| read_error(path, e);
        let open = || {
            if built_in {
                FileReader::open_seek_read(
                    &path.display().to_string(),
                    Box::new(std::io::Cursor::new(BLIZZARD_1996)),
                )
            } else {
                FileReader::open(path)
            }
        };
        // The header, owned, so the reader stays free to read variables.
        let (ds, _) = open().map_err(read_err)?.close();
        let mut reader = open().map_err(read_err)?;
        let WindVariables {
            u_name,
            v_name,
            dims,
            geographic,
        } = wind_variables(&ds)?;
        let (t_dim, y_dim, x_dim) = (dims[0].clone(), dims[1].clone(), dims[2].clone());
        let times_raw = coordinate(&mut reader, &t_dim).map_err(read_err)?;
        let t_units = ds
            .get_var(&t_dim)
            .and_then(|v| v.get_attr_as_string("units"))
            .unwrap_or_default();
        let t_scale = time_unit_seconds(&t_units).ok_or_else(|| WindError::Units {
            var: t_dim.clone(),
            units: t_units.clone(),
            expected: "'<seconds|minutes|hours|days> since …'",
        })?;
        let times: Vec<f64> = times_raw.iter().map(|t| t * t_scale).collect();
        let y_raw = coordinate(&mut reader, &y_dim).map_err(read_err)?;
        let x_raw = coordinate(&mut reader, &x_dim).map_err(read_err)?;
        for (name, c) in [(&t_dim, &times), (&y_dim, &y_raw), (&x_dim, &x_raw)] {
            if c.len() < 2 || c.iter().any(|v| !v.is_finite()) || c.windows(2).any(|w| w[1] <= w[0])
            {
                return Err(WindError::NotMonotonic {
                    coord: name.clone(),
                });
            }
        }
        let (x, y) = planar_axes(&ds, [&x_dim, &y_dim], &x_raw, &y_raw, geographic)?;
        let u = wind_values(&mut reader, &u_name).map_err(|e| e.into_wind(path))?;
        let v = wind_values(&mut reader, &v_name).map_err(|e| e.into_wind(path))?;
        let expected = times.len() * y.len() * x.len();
        if u.len() != expected || v.len() != expected {
            return Err(WindError::Dimensions { var: u_name, dims });
        }
        Ok(WindDataset {
            description: format!(
                "{}: {} times x {} {} x {} {}",
                path.display(),
                times.len(),
                y.len(),
                y_dim,
                x.len(),
                x_dim
            ),
            times,
            x,
            y,
            u,
            v,
        })
    }

    /// The trilinear interpolation of (u, v) at dataset time t (s) and position (m), clamped to the
    /// data's extent.
    pub fn sample(&self, t: f64, p: [f64; 2]) -> [f64; 2] {
        let (it, ft) = bracket(&self.times, t);
        let (iy, fy) = bracket(&self.y, p[1]);
        let (ix, fx) = bracket(&self.x, p[0]);
        let (nx, ny) = (self.x.len(), self.y.len());
        let mut out = [0.0; 2];
        for (c, field) in [&self.u, &self.v].into_iter().enumerate() {
            let at = |t: usize, y: usize, x: usize| field[(t * ny + y) * nx + x] as f64;
            let mut acc = 0.0;
            for (dt, wt) in [(0, 1.0 - ft), (1, ft)] {
                for (dy, wy) in [(0, 1.0 - fy), (1, fy)] {
                    for (dx, wx) in [(0, 1.0 - fx), (1, fx)] {
                        let w = wt * wy * wx;
                        if w != 0.0 {
                            acc += w * at(it + dt, iy + dy, ix + dx);
                        }
                    }
                }
            }
            out[c] = acc;
        }
        out
    }
}

/// The cell [i, i+1] of an increasing coordinate containing x and the fraction within it, with x
/// clamped to the coordinate's range.
fn bracket(c: &[f64], x: f64) -> (usize, f64) {
    let last = c.len() - 1;
    if x.is_nan() || x <= c[0] {
        return (0, 0.0);
    }
    if x >= c[last] {
        return (last - 1, 1.0);
    }
    let i = c.partition_point(|v| *v <= x) - 1;
    (i, (x - c[i]) / (c[i + 1] - c[i]))
}

fn coordinate(reader: &mut FileReader, name: &str) -> Result<Vec<f64>, netcdf3::error::ReadError> {
    Ok(as_f64(reader.read_var(name)?))
}

fn as_f64(d: DataVector) -> Vec<f64> {
    match d {
        DataVector::I8(v) => v.into_iter().map(f64::from).collect(),
        DataVector::U8(v) => v.into_iter().map(f64::from).collect(),
        DataVector::I16(v) => v.into_iter().map(f64::from).collect(),
        DataVector::I32(v) => v.into_iter().map(f64::from).collect(),
        DataVector::F32(v) => v.into_iter().map(f64::from).collect(),
        DataVector::F64(v) => v,
    }
}

/// Refuses, with a reason a person can act on, a path that is not a readable netCDF-3 file: one
/// that is missing, a folder, unreadable, or whose first bytes are not the netCDF-3 signature
/// (`CDF` then version 1 or 2). A netCDF-4 file (HDF5 inside) is named as such, with the command
/// that converts it.
fn check_signature(path: &Path) -> Result<(), WindError> {
    use std::io::Read;
    let refuse = |reason: String| WindError::Read {
        path: path.display().to_string(),
        reason,
    };
    let io_reason = |e: std::io::Error| match e.kind() {
        std::io::ErrorKind::NotFound => "there is no such file".to_string(),
        std::io::ErrorKind::PermissionDenied => "permission denied".to_string(),
        _ => e.to_string(),
    };
    if path.is_dir() {
        return Err(refuse("it is a folder, not a file".into()));
    }
    let mut head = Vec::with_capacity(8);
    std::fs::File::open(path)
        .and_then(|f| f.take(8).read_to_end(&mut head))
        .map_err(|e| refuse(io_reason(e)))?;
    match head.as_slice() {
        [b'C', b'D', b'F', 1 | 2, ..] => Ok(()),
        [b'C', b'D', b'F', 5, ..] => Err(refuse(
            "a CDF-5 (64-bit data) netCDF file; this reader takes netCDF-3 classic and 64-bit \
             offset files: convert it with `nccopy -k classic IN OUT`"
                .into(),
        )),
        [0x89, b'H', b'D', b'F', ..] => Err(refuse(
            "a netCDF-4 (HDF5) file, not a netCDF-3 one: convert it with \
             `nccopy -k classic IN OUT`"
                .into(),
        )),
        [] => Err(refuse("not a netCDF-3 file: it is empty".into())),
        other => Err(refuse(format!(
            "not a netCDF-3 file: it starts with {:?}, a netCDF-3 file with \"CDF\" and version \
             byte 1 or 2",
            String::from_utf8_lossy(&other[..other.len().min(4)])
        ))),
    }
}

/// The wind variables of a file's header and their (time, y, x) dimensions.
struct WindVariables {
    u_name: String,
    v_name: String,
    dims: Vec<String>,
    /// Latitude and longitude (else metres or kilometres).
    geographic: bool,
}

/// Finds the eastward and northward wind (by standard name, else by a usual name) and checks
/// that both have the same three dimensions, (time, lat, lon) or (time, y, x).
fn wind_variables(ds: &netcdf3::DataSet) -> Result<WindVariables, WindError> {
    let find = |standard: &str, names: &[&str]| -> Option<String> {
        ds.get_vars()
            .iter()
            .find(|v| v.get_attr_as_string("standard_name").as_deref() == Some(standard))
            .map(|v| v.name().to_string())
            .or_else(|| names.iter().find(|n| ds.has_var(n)).map(|n| n.to_string()))
    };
    let u_name = find("eastward_wind", U_NAMES).ok_or(WindError::Missing {
        what: "eastward wind variable",
        looked_for: "standard_name eastward_wind, or u/U/uwnd/u10/ua",
    })?;
    let v_name = find("northward_wind", V_NAMES).ok_or(WindError::Missing {
        what: "northward wind variable",
        looked_for: "standard_name northward_wind, or v/V/vwnd/v10/va",
    })?;
    let dims = ds
        .get_var(&u_name)
        .map(|v| v.dim_names())
        .unwrap_or_default();
    if dims.len() != 3 {
        return Err(WindError::Dimensions { var: u_name, dims });
    }
    let geographic = match (dims[1].as_str(), dims[2].as_str()) {
        ("lat" | "latitude", "lon" | "longitude") => true,
        ("y", "x") => false,
        _ => return Err(WindError::Dimensions { var: u_name, dims }),
    };
    if ds.get_var(&v_name).map(|v| v.dim_names()) != Some(dims.clone()) {
        let dims = ds
            .get_var(&v_name)
            .map(|v| v.dim_names())
            .unwrap_or_default();
        return Err(WindError::Dimensions { var: v_name, dims });
    }
    Ok(WindVariables {
        u_name,
        v_name,
        dims,
        geographic,
    })
}

/// The x and y axes in metres: longitude and latitude projected equirectangularly about the centre
/// latitude (so that the grid stays separable in x and y), or planar axes in m or km.
fn planar_axes(
    ds: &netcdf3::DataSet,
    [x_dim, y_dim]: [&str; 2],
    x_raw: &[f64],
    y_raw: &[f64],
    geographic: bool,
) -> Result<(Vec<f64>, Vec<f64>), WindError> {
    Ok(if geographic {
        // Equirectangular about the centre latitude: keeps the grid separable in x and y.
        let lat0 = 0.5 * (y_raw[0] + y_raw[y_raw.len() - 1]);
        let k = EARTH_RADIUS_M * std::f64::consts::PI / 180.0;
        let kx = k * lat0.to_radians().cos();
        (
            x_raw.iter().map(|l| l * kx).collect(),
            y_raw.iter().map(|l| l * k).collect(),
        )
    } else {
        let unit = |name: &str| {
            let units = ds
                .get_var(name)
                .and_then(|v| v.get_attr_as_string("units"))
                .unwrap_or_else(|| "m".into());
            match units.as_str() {
                "m" | "metre" | "meter" | "metres" | "meters" => Ok(1.0),
                "km" | "kilometre" | "kilometer" => Ok(1000.0),
                _ => Err(WindError::Units {
                    var: name.to_string(),
                    units,
                    expected: "m or km",
                }),
            }
        };
        let (sx, sy) = (unit(x_dim)?, unit(y_dim)?);
        (
            x_raw.iter().map(|v| v * sx).collect(),
            y_raw.iter().map(|v| v * sy).collect(),
        )
    })
}

/// A netCDF-3 reader's error as a sentence (its own `Display` is its `Debug`: a dump of the bytes
/// it could not parse).
fn read_error(path: &Path, e: netcdf3::error::ReadError) -> WindError {
    use netcdf3::error::ReadError;
    let reason = match e {
        ReadError::IOErrorKind(kind) => format!("reading failed: {}", std::io::Error::from(kind)),
        ReadError::ParseHeader(h) if h.header_is_incomplete() => {
            "the netCDF-3 header is truncated (an incomplete download?)".to_string()
        }
        ReadError::ParseHeader(h) => format!(
            "the netCDF-3 header is damaged (its {:?} is invalid)",
            h.kind
        ),
        ReadError::DataSet(d) => format!("the netCDF-3 header is inconsistent: {d:?}"),
        ReadError::VariableNotDefined(v) => format!("no variable {v:?}"),
        ReadError::VariableMismatchDataType { var_name, req, get } => {
            format!("variable {var_name:?} holds {get:?} values where {req:?} was expected")
        }
        ReadError::ComputationNumberOfRecords | ReadError::RecordIndexExceeded { .. } => {
            "the file is shorter than its header says (an incomplete download?)".to_string()
        }
        ReadError::Unexpected => "the netCDF-3 reader failed unexpectedly".to_string(),
    };
    WindError::Read {
        path: path.display().to_string(),
        reason,
    }
}

/// "hours since 1996-01-05 00:00:00" → 3600.
fn time_unit_seconds(units: &str) -> Option<f64> {
    let unit = units.split_whitespace().next()?.to_ascii_lowercase();
    let since = units.split_whitespace().nth(1)? == "since";
    let s = match unit.as_str() {
        "seconds" | "second" | "secs" | "sec" | "s" => 1.0,
        "minutes" | "minute" | "mins" | "min" => 60.0,
        "hours" | "hour" | "hrs" | "hr" | "h" => 3600.0,
        "days" | "day" | "d" => 86_400.0,
        _ => return None,
    };
    since.then_some(s)
}

enum ValueError {
    Read(netcdf3::error::ReadError),
    Wind(WindError),
}

impl ValueError {
    fn into_wind(self, path: &Path) -> WindError {
        match self {
            ValueError::Read(e) => read_error(path, e),
            ValueError::Wind(w) => w,
        }
    }
}

/// A wind variable in m/s: unpacked (scale_factor, add_offset), unit-converted, no missing values.
fn wind_values(reader: &mut FileReader, name: &str) -> Result<Vec<f32>, ValueError> {
    let var = reader
        .data_set()
        .get_var(name)
        .expect("checked by the caller");
    let units = var.get_attr_as_string("units").unwrap_or_default();
    let to_ms = match units.trim() {
        "m s-1" | "m/s" | "m s**-1" | "m.s-1" | "m s^-1" | "meters/second" | "metres/second"
        | "meter second-1" | "metre second-1" | "meters per second" | "m sec-1" => 1.0,
        "knots" | "knot" | "kt" | "kts" => 1852.0 / 3600.0,
        _ => {
            return Err(ValueError::Wind(WindError::Units {
                var: name.to_string(),
                units,
                expected: "a speed (m s-1, m/s or knots)",
            }));
        }
    };
    let attr = |a: &str| -> Option<f64> {
        var.get_attr_f64(a)
            .and_then(|v| v.first().copied())
            .or_else(|| {
                var.get_attr_f32(a)
                    .and_then(|v| v.first().map(|x| *x as f64))
            })
            .or_else(|| {
                var.get_attr_i16(a)
                    .and_then(|v| v.first().map(|x| *x as f64))
            })
            .or_else(|| {
                var.get_attr_i32(a)
                    .and_then(|v| v.first().map(|x| *x as f64))
            })
    };
    let fills: Vec<f64> = ["_FillValue", "missing_value"]
        .iter()
        .filter_map(|a| attr(a))
        .collect();
    let scale = attr("scale_factor").unwrap_or(1.0);
    let offset = attr("add_offset").unwrap_or(0.0);
    let name = name.to_string();
    let name = name.as_str();
    let raw = as_f64(reader.read_var(name).map_err(ValueError::Read)?);
    raw.into_iter()
        .enumerate()
        .map(|(index, r)| {
            if !r.is_finite() || fills.iter().any(|f| r == *f || (r as f32) == (*f as f32)) {
                return Err(ValueError::Wind(WindError::MissingValue {
                    var: name.to_string(),
                    index,
                    value: r,
                }));
            }
            Ok(((r * scale + offset) * to_ms) as f32)
        })
        .collect()
}

/// How a stretch of a dataset is laid onto a mission: mission position p (m) and time t (s) read
/// the data at `origin + p · spatial_scale` and `t0 + t · time_scale`. A spatial scale of 100 lays
/// 1270 km of weather onto a 12.7 km domain; a time scale of 24 plays 48 h of it in 2 h.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Placement {
    /// Data coordinates (m) of the mission's origin (the domain's corner (x0, y0)).
    pub origin: [f64; 2],
    /// Data metres per mission metre.
    pub spatial_scale: f64,
    /// Data time (s since the data's origin) at mission time 0.
    pub t0: f64,
    /// Data seconds per mission second.
    pub time_scale: f64,
}

/// A dataset laid onto a mission: the truth the simulated drones fly through.
#[derive(Debug, Clone)]
pub struct GriddedWind {
    data: WindDataset,
    placement: Placement,
    domain: Domain,
}

impl GriddedWind {
    /// Checks that the whole domain over [0, duration] lies inside the data.
    pub fn new(
        data: WindDataset,
        placement: Placement,
        domain: Domain,
        duration: f64,
    ) -> Result<Self, WindError> {
        for (field, v) in [
            ("placement.spatial_scale", placement.spatial_scale),
            ("placement.time_scale", placement.time_scale),
            ("duration", duration),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(WindError::NotPositive { field, value: v });
            }
        }
        let g = GriddedWind {
            data,
            placement,
            domain,
        };
        let [w, h] = domain.size();
        let (x_lo, y_lo) = (g.data_xy([0.0, 0.0])[0], g.data_xy([0.0, 0.0])[1]);
        let [x_hi, y_hi] = g.data_xy([w, h]);
        let checks = [
            ("x extent", x_lo, x_hi, &g.data.x),
            ("y extent", y_lo, y_hi, &g.data.y),
            (
                "time span",
                g.data_t(0.0),
                g.data_t(duration),
                &g.data.times,
            ),
        ];
        for (what, lo, hi, c) in checks {
            let (data_lo, data_hi) = (c[0], c[c.len() - 1]);
            if lo < data_lo || hi > data_hi {
                return Err(WindError::OutsideData {
                    what,
                    lo,
                    hi,
                    data_lo,
                    data_hi,
                });
            }
        }
        Ok(g)
    }

    /// Centres a window of the data on `centre` (data metres) at `t0` (data seconds).
    pub fn centred(
        data: WindDataset,
        centre: [f64; 2],
        spatial_scale: f64,
        t0: f64,
        time_scale: f64,
        domain: Domain,
        duration: f64,
    ) -> Result<Self, WindError> {
        let [w, h] = domain.size();
        let origin = [
            centre[0] - 0.5 * w * spatial_scale,
            centre[1] - 0.5 * h * spatial_scale,
        ];
        let placement = Placement {
            origin,
            spatial_scale,
            t0,
            time_scale,
        };
        GriddedWind::new(data, placement, domain, duration)
    }

    pub fn placement(&self) -> &Placement {
        &self.placement
    }

    pub fn dataset(&self) -> &WindDataset {
        &self.data
    }

    fn data_xy(&self, p: [f64; 2]) -> [f64; 2] {
        let [x0, y0] = self.domain.origin();
        let s = self.placement.spatial_scale;
        [
            self.placement.origin[0] + (p[0] - x0) * s,
            self.placement.origin[1] + (p[1] - y0) * s,
        ]
    }

    fn data_t(&self, t: f64) -> f64 {
        self.placement.t0 + t * self.placement.time_scale
    }
}

impl WindField for GriddedWind {
    fn wind(&self, t: f64, p: [f64; 2]) -> [f64; 2] {
        self.data.sample(self.data_t(t), self.data_xy(p))
    }
}

/// The bytes of the shipped dataset (365 KB), built in so that the demo runs from an installed or
/// copied `clarity-sim` (and the `clarity-agent`s it launches) without the source tree.
const BLIZZARD_1996: &[u8] = include_bytes!("../data/blizzard1996_wind.nc");

/// The wind dataset shipped with the repository: surface wind of the January 1996 blizzard
/// (`sim/data/README.md` has its origin and licence). [`WindDataset::open`] reads its built-in
/// copy when this path does not exist.
pub fn blizzard_1996_path() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("data/blizzard1996_wind.nc")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_built_in_blizzard_reads_as_the_shipped_file() {
        let path = blizzard_1996_path();
        let file = WindDataset::read(&path, false).unwrap();
        let built_in = WindDataset::read(&path, true).unwrap();
        assert_eq!(
            (&file.times, &file.x, &file.y, &file.description),
            (
                &built_in.times,
                &built_in.x,
                &built_in.y,
                &built_in.description
            )
        );
        assert!(file.u == built_in.u && file.v == built_in.v);
    }
}
