//! The evaluation loop's [`Camera`] backed by the CPU renderer.

use image::RgbImage;

use crate::city::CityMap;
use crate::eval::Camera;
use crate::pose::Pose;
use crate::render::{CameraParams, Renderer};

/// A renderer for one map plus the camera intrinsics (224x224, 90 degree HFOV by default).
pub struct MapCamera {
    pub renderer: Renderer,
    pub params: CameraParams,
}

impl MapCamera {
    pub fn new(map: &CityMap, params: CameraParams) -> Self {
        MapCamera { renderer: Renderer::new(map), params }
    }
}

impl Camera for MapCamera {
    fn render(&self, pose: &Pose) -> RgbImage {
        self.renderer.render_image(pose, &self.params)
    }
}
