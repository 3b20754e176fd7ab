//! `worldfly_sim`: the Urban Canyon Traversal simulator and benchmark.
//!
//! Module map (one concept each):
//! - [`city`]: the map data model and file format (shared by everything below).
//! - [`citygen`]: seeded procedural cities and the canonical benchmark maps.
//! - [`pose`]: the UAV/camera pose (position, yaw).
//! - [`render`]: first-person CPU renderer and its benchmark.
//! - [`spatial`]: uniform-grid index: collision, ray casts, clearance.
//! - [`skeleton`], [`graph`]: bird's-eye street raster, thinning, street graph, intersections.
//! - [`uav`]: kinematics of the 10 primitives and the collision rule.
//! - [`expert`]: the A* demonstration planner.
//! - [`metrics`]: NE, SR, OSR, SPL, ... and the summary.
//! - [`episodes`], [`splits`]: episode sampling, the intersection partition, train/easy/hard.
//! - [`instructions`]: route -> English instruction (templates; optional LLM merge).
//! - [`policy`], [`eval`], [`camera`]: the policy contract, reference policies, the evaluation loop.
//! - [`datagen`], [`stats`]: OpenFly-format dataset export; split statistics and plots.
//! - [`voting`]: the paper's temporal action voting (action cache m, decay alpha).
//! - [`consensus`]: sampling consensus (N sampled chunks per step, the most frequent first action).
//! - [`takeover`]: takeover episodes (the policy flies, the A* expert takes over) for DAgger-style training data.
//! - [`replan`]: demonstrations planned again with other expert settings (street-aligned training data).
//! - [`perturb`]: perturbed demonstrations (random moves injected into the expert's flight, then its recovery), DART-style training data.
//! - [`imagination`]: PSNR / SSIM of imagined future frames against rendered ones.
//! - [`report`], [`frames_out`]: the report folder of a run (maps, chart, report.md); `--save-frames` sheets.
//! - [`cli`]: the `sim-client` command line (in the library so tests can run it as a subprocess).
//! - [`remote`], [`wire_eval`]: the gRPC planner client (retries, load sharing) and the
//!   concurrent evaluation of a split against it (`--policy server`).

pub mod camera;
pub mod cli;
pub mod city;
pub mod citygen;
pub mod pose;
pub mod render;
pub mod spatial;
pub mod datagen;
pub mod episodes;
pub mod eval;
pub mod expert;
pub mod graph;
pub mod instructions;
pub mod llm;
pub mod metrics;
pub mod policy;
pub mod remote;
pub mod skeleton;
pub mod splits;
pub mod stats;
pub mod uav;
pub mod wire_eval;
pub mod imagination;
pub mod report;
pub mod frames_out;
pub mod voting;
pub mod consensus;
pub mod corridor;
pub mod takeover;
pub mod perturb;
pub mod uncertainty;
pub mod compare;
pub mod failures;
pub mod replan;
pub mod approach;
