//! policystop-server: a runtime safety monitor that scores robot episodes step by step with
//! TorchScript detector bundles and decides when the policy must stop.

pub mod auth;
pub mod bundle;
pub mod config;
pub mod convert;
pub mod device;
pub mod episode;
pub mod error;
pub mod health;
pub mod inference;
pub mod metrics;
pub mod oversize;
pub mod scoring;
pub mod server;
pub mod service;
pub mod session;
pub mod tls;

/// Types generated from `proto/policystop/v1/policystop.proto`.
// StopCheckResponse's `opened` (the detector's info, sensor names included) outweighs its
// `decision`; it is sent once per session, so the size of the oneof costs nothing worth boxing.
#[allow(clippy::large_enum_variant)]
pub mod pb {
    tonic::include_proto!("policystop.v1");

    /// Encoded descriptors of the policystop API, for server reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        include_bytes!(concat!(env!("OUT_DIR"), "/policystop_descriptor.bin"));
}
