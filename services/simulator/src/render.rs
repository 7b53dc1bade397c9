//! Offscreen rendering of a world's cameras (agentview, wrist) to RGB, through MuJoCo's renderer
//! on EGL; on CPU-only machines Mesa's llvmpipe draws it.

use crate::world::World;
use ipc_schema::names::Camera;
use mujoco_rs::prelude::*;
use mujoco_rs::renderer::MjRenderer;
use mujoco_rs::wrappers::mj_model::MjtObjBase as MjtObj;
use std::path::Path;

/// Image width and height (LIBERO's 256x256).
pub const IMAGE_SIZE: u32 = 256;

/// Errors of rendering.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error("the scene has no camera {0}")]
    NoCamera(Camera),
    #[error("cannot start the offscreen renderer (EGL; on Debian install libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0): {0}")]
    Start(String),
    #[error("rendering failed: {0}")]
    Draw(String),
    #[error("cannot write {path}: {message}")]
    Write { path: String, message: String },
}

/// A renderer bound to one world's model.
pub struct Renderer {
    renderer: MjRenderer,
    cameras: Vec<(Camera, usize)>,
}

impl Renderer {
    /// Starts an offscreen renderer for `env`'s model.
    pub fn new(env: &mut impl World) -> Result<Self, RenderError> {
        let names: Vec<(Camera, String)> = Camera::ALL.iter().map(|&c| (c, env.camera_name(c).to_string())).collect();
        let model = env.data_mut().model();
        let mut cameras = Vec::new();
        for (camera, name) in names {
            if let Some(id) = model.name_to_id(MjtObj::mjOBJ_CAMERA, &name) {
                cameras.push((camera, id));
            }
        }
        let first = cameras.first().map(|c| c.1).ok_or(RenderError::NoCamera(Camera::Agentview))?;
        let renderer = MjRenderer::builder()
            .width(IMAGE_SIZE)
            .height(IMAGE_SIZE)
            .rgb(true)
            .depth(false)
            .camera(MjvCamera::new_fixed(first))
            .png_compression(mujoco_rs::renderer::png::Compression::Balanced)
            .build(model)
            .map_err(|e| RenderError::Start(e.to_string()))?;
        Ok(Self { renderer, cameras })
    }

    fn aim(&mut self, camera: Camera) -> Result<(), RenderError> {
        let id = self.cameras.iter().find(|(c, _)| *c == camera).map(|c| c.1).ok_or(RenderError::NoCamera(camera))?;
        self.renderer.set_camera(MjvCamera::new_fixed(id));
        Ok(())
    }

    fn draw(&mut self, env: &mut impl World) -> Result<(), RenderError> {
        self.renderer.sync_data(env.data_mut()).map_err(|e| RenderError::Draw(e.to_string()))?;
        self.renderer.render().map_err(|e| RenderError::Draw(e.to_string()))
    }

    /// The current image of `camera`, RGB bytes, row-major, IMAGE_SIZE x IMAGE_SIZE.
    pub fn capture(&mut self, env: &mut impl World, camera: Camera) -> Result<Vec<u8>, RenderError> {
        self.aim(camera)?;
        self.draw(env)?;
        self.renderer.rgb_flat().map(<[u8]>::to_vec).ok_or_else(|| RenderError::Draw("no RGB buffer".into()))
    }

    /// Writes the current image of `camera` as a PNG file.
    pub fn save_png(&mut self, env: &mut impl World, camera: Camera, path: &Path) -> Result<(), RenderError> {
        self.aim(camera)?;
        self.draw(env)?;
        self.renderer
            .save_rgb(path)
            .map_err(|e| RenderError::Write { path: path.display().to_string(), message: e.to_string() })
    }
}
