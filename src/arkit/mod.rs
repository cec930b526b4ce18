//! ARKit-52 blendshape curves: the 52 names in Live Link Face's order, the basis of a neutral
//! (the ICT shapes moved onto it by deformation transfer), and the per-frame bounded
//! least-squares solve with its residual. See `docs/formats.md` (ARKit curves).

pub mod basis;
pub mod names;
pub mod rig;
pub mod solve;

pub use basis::{ArkitBasis, DEFAULT_CACHE_CAPACITY, millimetres_per_unit};
pub use names::{
    ARKIT_COUNT, ARKIT_NAMES, ICT_WITHOUT_ARKIT, LIVE_LINK_CURVE_COUNT, LIVE_LINK_ROTATIONS,
    ict_sources, pascal_case,
};
pub use rig::{ArkitError, ArkitFrame, ArkitRig, RIDGE};
