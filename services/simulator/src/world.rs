//! What the episode loop, the renderer and the service ask of a world, so the lite world
//! ([`crate::Env`]) and the real LIBERO ([`crate::real_env::RealEnv`]) serve the same observation
//! and action messages.

use crate::env::Env;
use crate::real_env::RealEnv;
use ipc_schema::messages::{Observation, ACTION_DIM};
use ipc_schema::names::Camera;
use mujoco_rs::prelude::*;
use std::sync::Arc;

/// A task's world, reset by its owner: step a 7-d action, evaluate the goal, observe.
pub trait World {
    /// One 20 Hz control step of a LIBERO action.
    fn apply(&mut self, action: &[f32; ACTION_DIM]);
    /// Control steps taken since the settle steps.
    fn step_count(&self) -> u32;
    /// Whether the task's goal holds now.
    fn goal_reached(&self) -> bool;
    /// The observation at the current step.
    fn observation(&self, episode_id: u64, max_steps: u32) -> Observation;
    /// The MuJoCo state, for the renderer.
    fn data_mut(&mut self) -> &mut MjData<Arc<MjModel>>;
    /// The scene's name of a camera.
    fn camera_name(&self, camera: Camera) -> &str {
        camera.name()
    }
}

/// An observation of `task` at `step` with nothing observed yet: what each world fills in.
pub fn observation_of(task: &cotbus_libero::Task, episode_id: u64, step: u32, max_steps: u32) -> Observation {
    Observation { suite: task.suite as u32, task: task.index, episode_id, step, max_steps, ..Observation::default() }
}

impl World for Env {
    fn apply(&mut self, action: &[f32; ACTION_DIM]) {
        Env::apply(self, action)
    }
    fn step_count(&self) -> u32 {
        Env::step_count(self)
    }
    fn goal_reached(&self) -> bool {
        Env::goal_reached(self)
    }
    fn observation(&self, episode_id: u64, max_steps: u32) -> Observation {
        Env::observation(self, episode_id, max_steps)
    }
    fn data_mut(&mut self) -> &mut MjData<Arc<MjModel>> {
        Env::data_mut(self)
    }
}

impl World for RealEnv {
    fn apply(&mut self, action: &[f32; ACTION_DIM]) {
        RealEnv::apply(self, action)
    }
    fn step_count(&self) -> u32 {
        RealEnv::step_count(self)
    }
    fn goal_reached(&self) -> bool {
        RealEnv::goal_reached(self)
    }
    fn observation(&self, episode_id: u64, max_steps: u32) -> Observation {
        RealEnv::observation(self, episode_id, max_steps)
    }
    fn data_mut(&mut self) -> &mut MjData<Arc<MjModel>> {
        RealEnv::data_mut(self)
    }
    fn camera_name(&self, camera: Camera) -> &str {
        let c = &self.real_task().cameras;
        match camera {
            Camera::Agentview => &c.agentview,
            Camera::Wrist => &c.eye_in_hand,
        }
    }
}
