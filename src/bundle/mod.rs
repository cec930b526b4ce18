//! Model bundles: manifest, topology file, weights, checksums, load/save.

pub mod arkit_basis;
pub mod manifest;
pub mod template;
pub mod topology;
pub mod weights;

pub use manifest::{
    Manifest, ManifestError, TopologySection, WeightsDtype, sha256_file, sha256_hex,
};
pub use topology::{HierarchyConfig, Level, Topology, TopologyError, Transition};
pub mod model;
