//! `worldfly-proto`: the `worldfly.v1` wire contract and the action space.
//!
//! - [`v1`]: the prost/tonic code generated from `proto/worldfly/v1/planner.proto`
//!   (messages, the `Planner` client and server).
//! - [`FILE_DESCRIPTOR_SET`]: the encoded descriptor set, for gRPC reflection.
//! - [`action`]: the 10 navigation primitives, their 8-dim vectors and the
//!   floor-and-match decoding rule. Both the model side (server, trainer) and the
//!   simulator side (sim-client) use this one table, so they agree exactly.
//! - [`frame`]: wire frames (RGB8 / PNG / JPEG) to and from RGB images, with
//!   errors that name the field.
//! - [`odometry`]: distance flown and yaw turned since an episode started, the
//!   input of models trained with `odometry_conditioning`.

pub mod action;
pub mod frame;
pub mod odometry;

/// Code generated from `worldfly/v1/planner.proto`.
pub mod v1 {
    #![allow(clippy::all, missing_docs)]
    tonic::include_proto!("worldfly.v1");
}

/// The encoded `FileDescriptorSet` of `worldfly.v1`, for `tonic-reflection`.
pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("worldfly_v1_descriptor");

pub use odometry::{odometry_feature_count, Odometry, ODOMETRY_FEATURES, ODOMETRY_LEG_FEATURES};
pub use action::{decode_action, DecodedAction, Motion, Primitive, ACTION_DIM, NUM_PRIMITIVES};
