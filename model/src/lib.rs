//! The WorldFly model (not yet: see issue 4).
pub mod text;
