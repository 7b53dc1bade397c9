//! LIBERO's action convention: a 7-D row in [-1, 1], scaled per control step.

use ipc_schema::messages::ACTION_DIM;

/// Metres of hand motion for a full-scale action component (per control step).
pub const POS_SCALE: f64 = 0.05;
/// Radians of hand rotation (axis-angle delta) for a full-scale action component.
pub const ROT_SCALE: f64 = 0.5;
/// No-op steps before the policy acts, as LIBERO's evaluation runs them.
pub const SETTLE_STEPS: u32 = 10;
/// The no-op action: stand still, gripper open.
pub const NOOP: [f32; ACTION_DIM] = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0];
