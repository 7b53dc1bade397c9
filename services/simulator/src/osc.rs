//! robosuite's OSC_POSE controller and Panda gripper (robosuite 1.4.0, `controllers/osc.py`,
//! `utils/control_utils.py`, `models/grippers/panda_gripper.py`), in the form LIBERO configures
//! them: delta commands, fixed impedance (kp 150, critically damped), decoupled position and
//! orientation, a nullspace pull toward the robot's initial posture, no interpolator, no limits.
//!
//! A LIBERO action is [dx, dy, dz, droll, dpitch, dyaw, gripper] in [-1, 1]. At the first substep
//! of a control step the position goal becomes the end effector's position plus 0.05 m times the
//! first three values, and (only when some rotation value is non-zero) the orientation goal
//! becomes R(0.5 rad times the axis-angle) times the current orientation; otherwise the old
//! orientation goal stays. At every substep the torques are recomputed from the current state.
//! The gripper command moves by 0.01 per substep toward open (-1) or closed (+1), by the sign of
//! the gripper value.

use cotbus_libero::real::{ControllerReading, RobotConstants};
use nalgebra::{Matrix3, SMatrix, SVector, Vector3};

/// The Panda's arm joints.
pub const ARM: usize = 7;
type Mat6x7 = SMatrix<f64, 6, ARM>;
type Mat7 = SMatrix<f64, ARM, ARM>;
type Vec7 = SVector<f64, ARM>;

/// What the controller reads of the robot at one substep.
#[derive(Debug, Clone)]
pub struct ArmState {
    /// End-effector (grip site) position.
    pub ee_pos: Vector3<f64>,
    /// End-effector orientation.
    pub ee_ori: Matrix3<f64>,
    /// End-effector linear and angular velocity (J qvel over every dof).
    pub ee_vel: Vector3<f64>,
    pub ee_angvel: Vector3<f64>,
    /// Translational and rotational Jacobian rows, arm columns only.
    pub jac: Mat6x7,
    /// The arm's block of the joint-space inertia matrix.
    pub mass: Mat7,
    /// Gravity, Coriolis and centrifugal forces on the arm joints (qfrc_bias).
    pub bias: Vec7,
    pub q: Vec7,
    pub qdot: Vec7,
}

impl ArmState {
    /// A reading the export recorded ([`ControllerReading`]); the bias is read live.
    pub fn from_reading(r: &ControllerReading) -> Self {
        Self {
            ee_pos: Vector3::from_column_slice(&r.ee_pos),
            ee_ori: Matrix3::from_row_slice(&r.ee_ori),
            ee_vel: Vector3::from_column_slice(&r.ee_vel),
            ee_angvel: Vector3::from_column_slice(&r.ee_angvel),
            jac: Mat6x7::from_row_slice(&r.jac),
            mass: Mat7::from_row_slice(&r.mass),
            bias: Vec7::zeros(),
            q: Vec7::from_column_slice(&r.q),
            qdot: Vec7::from_column_slice(&r.qdot),
        }
    }
}

/// The controller's state between substeps: its goals and the gripper's command.
#[derive(Debug, Clone)]
pub struct Osc {
    kp: [f64; 6],
    kd: [f64; 6],
    scale: [f64; 6],
    input_min: [f64; 6],
    input_max: [f64; 6],
    offset_in: [f64; 6],
    offset_out: [f64; 6],
    posture: Vec7,
    nullspace_kp: f64,
    torque_low: Vec7,
    torque_high: Vec7,
    gripper_speed: f64,
    initial_goal_ori: Matrix3<f64>,
    goal_pos: Vector3<f64>,
    goal_ori: Matrix3<f64>,
    gripper: [f64; 2],
}

impl Osc {
    /// A controller with the exported constants, in the state a reset leaves it.
    pub fn new(c: &RobotConstants) -> Self {
        let scale = [0, 1, 2, 3, 4, 5]
            .map(|k| (c.output_max[k] - c.output_min[k]).abs() / (c.input_max[k] - c.input_min[k]).abs());
        let initial_goal_ori = Matrix3::from_row_slice(&c.initial_goal_ori);
        Self {
            kp: c.kp,
            kd: c.kd,
            scale,
            input_min: c.input_min,
            input_max: c.input_max,
            offset_in: [0, 1, 2, 3, 4, 5].map(|k| (c.input_max[k] + c.input_min[k]) / 2.0),
            offset_out: [0, 1, 2, 3, 4, 5].map(|k| (c.output_max[k] + c.output_min[k]) / 2.0),
            posture: Vec7::from_iterator(c.nullspace_posture.iter().copied()),
            nullspace_kp: c.nullspace_kp,
            torque_low: Vec7::from_iterator(c.torque_low.iter().copied()),
            torque_high: Vec7::from_iterator(c.torque_high.iter().copied()),
            gripper_speed: c.gripper_speed,
            initial_goal_ori,
            goal_pos: Vector3::zeros(),
            goal_ori: initial_goal_ori,
            gripper: [0.0; 2],
        }
    }

    /// Back to the state after a reset: the orientation goal of the posture, the gripper command 0.
    pub fn reset(&mut self) {
        self.goal_ori = self.initial_goal_ori;
        self.goal_pos = Vector3::zeros();
        self.gripper = [0.0; 2];
    }

    /// The first substep of a control step: new goals from the arm part of the action.
    pub fn set_goal(&mut self, arm_action: &[f64; 6], state: &ArmState) {
        let d = [0, 1, 2, 3, 4, 5].map(|k| {
            let a = arm_action[k].clamp(self.input_min[k], self.input_max[k]);
            (a - self.offset_in[k]) * self.scale[k] + self.offset_out[k]
        });
        // robosuite keeps the old orientation goal unless some rotation is exactly non-zero
        // (math.isclose with no absolute tolerance).
        if d[3] != 0.0 || d[4] != 0.0 || d[5] != 0.0 {
            self.goal_ori = rotation_from_axis_angle(Vector3::new(d[3], d[4], d[5])) * state.ee_ori;
        }
        self.goal_pos = state.ee_pos + Vector3::new(d[0], d[1], d[2]);
    }

    /// The arm torques for this substep, clipped to the actuators' limits.
    pub fn torques(&self, s: &ArmState) -> Vec7 {
        let pos_err = self.goal_pos - s.ee_pos;
        let ori_err = orientation_error(&self.goal_ori, &s.ee_ori);
        let force = Vector3::from_fn(|k, _| pos_err[k] * self.kp[k] - s.ee_vel[k] * self.kd[k]);
        let torque = Vector3::from_fn(|k, _| ori_err[k] * self.kp[k + 3] - s.ee_angvel[k] * self.kd[k + 3]);
        let m_inv = s.mass.try_inverse().unwrap_or_else(|| s.mass.pseudo_inverse(1e-15).unwrap_or(Mat7::zeros()));
        let j_pos = s.jac.fixed_rows::<3>(0).into_owned();
        let j_ori = s.jac.fixed_rows::<3>(3).into_owned();
        let lambda_full = pinv6(&(s.jac * m_inv * s.jac.transpose()));
        let lambda_pos = pinv3(&(j_pos * m_inv * j_pos.transpose()));
        let lambda_ori = pinv3(&(j_ori * m_inv * j_ori.transpose()));
        let j_bar = m_inv * s.jac.transpose() * lambda_full;
        let nullspace = Mat7::identity() - j_bar * s.jac;
        let f = lambda_pos * force;
        let t = lambda_ori * torque;
        let wrench = SVector::<f64, 6>::new(f[0], f[1], f[2], t[0], t[1], t[2]);
        let mut out = s.jac.transpose() * wrench + s.bias;
        let kv = self.nullspace_kp.sqrt() * 2.0;
        let pose = s.mass * ((self.posture - s.q) * self.nullspace_kp - s.qdot * kv);
        out += nullspace.transpose() * pose;
        Vec7::from_fn(|k, _| out[k].clamp(self.torque_low[k], self.torque_high[k]))
    }

    /// One substep of the gripper: the command moves toward the action's sign; returns it.
    pub fn gripper_step(&mut self, gripper_action: f64) -> [f64; 2] {
        let sign = if gripper_action > 0.0 {
            1.0
        } else if gripper_action < 0.0 {
            -1.0
        } else {
            0.0
        };
        self.gripper[0] = (self.gripper[0] - self.gripper_speed * sign).clamp(-1.0, 1.0);
        self.gripper[1] = (self.gripper[1] + self.gripper_speed * sign).clamp(-1.0, 1.0);
        self.gripper
    }
}

/// numpy's `pinv` (SVD, singular values under 1e-15 of the largest dropped) for a 3x3 matrix.
fn pinv3(m: &Matrix3<f64>) -> Matrix3<f64> {
    let svd = m.svd(true, true);
    let eps = 1e-15 * svd.singular_values.max();
    svd.pseudo_inverse(eps).unwrap_or(Matrix3::zeros())
}

/// As [`pinv3`], 6x6.
fn pinv6(m: &SMatrix<f64, 6, 6>) -> SMatrix<f64, 6, 6> {
    let svd = m.svd(true, true);
    let eps = 1e-15 * svd.singular_values.max();
    svd.pseudo_inverse(eps).unwrap_or(SMatrix::<f64, 6, 6>::zeros())
}

/// robosuite's `orientation_error`: half the sum of the cross products of matching columns.
pub fn orientation_error(desired: &Matrix3<f64>, current: &Matrix3<f64>) -> Vector3<f64> {
    let mut e = Vector3::zeros();
    for k in 0..3 {
        e += current.column(k).cross(&desired.column(k));
    }
    e * 0.5
}

/// The rotation of an axis-angle vector (robosuite's axisangle2quat then quat2mat).
pub fn rotation_from_axis_angle(v: Vector3<f64>) -> Matrix3<f64> {
    let angle = v.norm();
    if angle == 0.0 {
        return Matrix3::identity();
    }
    let axis = v / angle;
    let (s, c) = ((angle / 2.0).sin(), (angle / 2.0).cos());
    let (x, y, z, w) = (axis[0] * s, axis[1] * s, axis[2] * s, c);
    // quat2mat scales by sqrt(2 / |q|^2) and builds the matrix from the outer product.
    let f = (2.0 / (x * x + y * y + z * z + w * w)).sqrt();
    let (x, y, z, w) = (x * f, y * f, z * f, w * f);
    Matrix3::new(
        1.0 - y * y - z * z,
        x * y - z * w,
        x * z + y * w,
        x * y + z * w,
        1.0 - x * x - z * z,
        y * z - x * w,
        x * z - y * w,
        y * z + x * w,
        1.0 - x * x - y * y,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_rotation_about_z_turns_x_into_y() {
        let r = rotation_from_axis_angle(Vector3::new(0.0, 0.0, std::f64::consts::FRAC_PI_2));
        let y = r * Vector3::new(1.0, 0.0, 0.0);
        assert!((y - Vector3::new(0.0, 1.0, 0.0)).norm() < 1e-12, "{y}");
        assert_eq!(rotation_from_axis_angle(Vector3::zeros()), Matrix3::identity());
    }

    #[test]
    fn the_orientation_error_of_a_small_turn_is_that_turn() {
        let turn = Vector3::new(0.01, -0.02, 0.015);
        let current = rotation_from_axis_angle(Vector3::new(0.3, 0.1, -0.2));
        let desired = rotation_from_axis_angle(turn) * current;
        let e = orientation_error(&desired, &current);
        assert!((e - turn).norm() < 1e-5, "{e} against {turn}");
        assert!(orientation_error(&current, &current).norm() < 1e-15);
    }

    #[test]
    fn the_gripper_command_ramps_by_its_speed_and_saturates() {
        let c = RobotConstants {
            arm_joints: vec![String::new(); 7],
            arm_actuators: vec![String::new(); 7],
            gripper_joints: vec![],
            gripper_actuators: vec![String::new(); 2],
            eef_site: String::new(),
            eef_body: String::new(),
            kp: [150.0; 6],
            kd: [2.0 * 150f64.sqrt(); 6],
            input_max: [1.0; 6],
            input_min: [-1.0; 6],
            output_max: [0.05, 0.05, 0.05, 0.5, 0.5, 0.5],
            output_min: [-0.05, -0.05, -0.05, -0.5, -0.5, -0.5],
            nullspace_posture: vec![0.0; 7],
            nullspace_kp: 10.0,
            torque_low: vec![-80.0; 7],
            torque_high: vec![80.0; 7],
            gripper_speed: 0.01,
            control_freq: 20.0,
            model_timestep: 0.002,
            initial_goal_ori: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        };
        let mut osc = Osc::new(&c);
        assert_eq!(osc.gripper_step(-1.0), [0.01, -0.01], "opening moves the left command up");
        for _ in 0..200 {
            osc.gripper_step(-0.3);
        }
        assert_eq!(osc.gripper, [1.0, -1.0]);
        assert_eq!(osc.gripper_step(0.0), [1.0, -1.0], "a zero command holds");
        osc.gripper_step(1.0);
        assert!((osc.gripper[0] - 0.99).abs() < 1e-12);
        osc.reset();
        assert_eq!(osc.gripper, [0.0, 0.0]);
        assert_eq!(c.substeps(), 25);
    }
}
