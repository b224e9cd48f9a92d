//! The OpenAPI schemas of the model types that live in other modules, by wire mirror types; a test
//! checks that each mirror lists exactly the keys the type serialises.

use crate::mission::plan::Plan;
use crate::model::estimator::FieldModel;
use crate::model::grid::DomainSpec;

/// Implements `ToSchema` for a model type by its wire mirror.
macro_rules! schema_by_mirror {
    ($ty:ty, $name:literal, $mirror:ty) => {
        impl utoipa::PartialSchema for $ty {
            fn schema() -> utoipa::openapi::RefOr<utoipa::openapi::schema::Schema> {
                <$mirror as utoipa::PartialSchema>::schema()
            }
        }
        impl utoipa::ToSchema for $ty {
            fn name() -> std::borrow::Cow<'static, str> {
                std::borrow::Cow::Borrowed($name)
            }
            fn schemas(
                schemas: &mut Vec<(
                    String,
                    utoipa::openapi::RefOr<utoipa::openapi::schema::Schema>,
                )>,
            ) {
                <$mirror as utoipa::ToSchema>::schemas(schemas)
            }
        }
    };
}

pub mod wire {
    //! Mirrors of the wire forms of model types from other modules, for their OpenAPI schemas only.
    #![allow(dead_code)]

    use crate::mission::plan::{Disc, PositionTrack};
    use crate::model::kernel::{Matern, SpatialKernel, SpatialShape, TemporalKernel};
    use utoipa::ToSchema;

    /// The domain rectangle [x0, x0 + width] × [y0, y0 + height] (m).
    #[derive(ToSchema)]
    pub struct DomainWire {
        #[schema(default = 0.0)]
        pub x0_m: Option<f64>,
        #[schema(default = 0.0)]
        pub y0_m: Option<f64>,
        pub width_m: f64,
        pub height_m: f64,
    }

    /// The field model: separable kernel k_T(t − t') ρ(p, p'), measurement noise σ_m and the number
    /// of components measured together.
    #[derive(ToSchema)]
    pub struct FieldModelWire {
        pub temporal: TemporalKernel,
        pub spatial: SpatialKernel,
        /// σ_m, > 0.
        pub noise_std: f64,
        /// ≥ 1 (wind: 2).
        pub components: usize,
    }

    /// A temporal Matérn kernel.
    #[derive(ToSchema)]
    pub struct TemporalKernelWire {
        pub kind: Matern,
        /// σ of the field (> 0).
        pub sigma: f64,
        /// ℓ_t (s, > 0).
        pub lengthscale_s: f64,
    }

    /// Smoothness of a temporal Matérn kernel.
    #[derive(ToSchema)]
    #[allow(non_camel_case_types)]
    pub enum MaternWire {
        matern12,
        matern32,
        matern52,
    }

    /// A spatial correlation.
    #[derive(ToSchema)]
    pub struct SpatialKernelWire {
        pub kind: SpatialShape,
        /// ℓ_s (m, > 0).
        pub lengthscale_m: f64,
    }

    /// Shape of a spatial correlation.
    #[derive(ToSchema)]
    #[allow(non_camel_case_types)]
    pub enum SpatialShapeWire {
        matern12,
        matern32,
        matern52,
        squared_exponential,
    }

    /// How readings off the grid are assimilated. `exact`: every measured position joins the
    /// filter state, so it equals the exact batch GP; its memory grows with the positions measured
    /// and the mission's memory budget may refuse later steps. `conservative` (the default): the
    /// reported variance is never below the exact posterior's. `white`: kriging residuals treated
    /// as white in time, which is over-confident off the grid (reported variance below the exact
    /// one wherever readings were off the grid); kept for comparison.
    #[derive(ToSchema)]
    #[allow(non_camel_case_types)]
    pub enum AssimilationWire {
        exact,
        conservative,
        white,
    }

    /// A committed plan: reference positions and the tube radius R around them.
    #[derive(ToSchema)]
    pub struct PlanWire {
        pub track: PositionTrack,
        /// R (m, ≥ 0).
        pub tube_radius: f64,
    }

    /// Reference positions p(t0 + k dt), then the rest disc.
    #[derive(ToSchema)]
    pub struct PositionTrackWire {
        pub t0: f64,
        /// > 0.
        pub dt: f64,
        /// At least one.
        pub positions: Vec<[f64; 2]>,
        pub rest: Disc,
    }

    /// A closed disc (m).
    #[derive(ToSchema)]
    pub struct DiscWire {
        pub center: [f64; 2],
        /// ≥ 0.
        pub radius: f64,
    }
}

schema_by_mirror!(DomainSpec, "DomainSpec", wire::DomainWire);
schema_by_mirror!(FieldModel, "FieldModel", wire::FieldModelWire);
schema_by_mirror!(
    crate::model::kernel::TemporalKernel,
    "TemporalKernel",
    wire::TemporalKernelWire
);
schema_by_mirror!(crate::model::kernel::Matern, "Matern", wire::MaternWire);
schema_by_mirror!(
    crate::model::kernel::SpatialKernel,
    "SpatialKernel",
    wire::SpatialKernelWire
);
schema_by_mirror!(
    crate::model::kernel::SpatialShape,
    "SpatialShape",
    wire::SpatialShapeWire
);
schema_by_mirror!(
    crate::model::estimator::Assimilation,
    "Assimilation",
    wire::AssimilationWire
);
schema_by_mirror!(Plan, "Plan", wire::PlanWire);
schema_by_mirror!(
    crate::mission::plan::PositionTrack,
    "PositionTrack",
    wire::PositionTrackWire
);
schema_by_mirror!(crate::mission::plan::Disc, "Disc", wire::DiscWire);
