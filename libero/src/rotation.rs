//! Quaternion helpers (w, x, y, z), MuJoCo's convention.

/// Hamilton product a * b.
pub fn quat_mul(a: [f64; 4], b: [f64; 4]) -> [f64; 4] {
    [
        a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
        a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
        a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
        a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0],
    ]
}

/// Unit quaternion of the rotation `v` (axis-angle vector, radians).
pub fn quat_from_axis_angle(v: [f64; 3]) -> [f64; 4] {
    let angle = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    if angle < 1e-12 {
        return [1.0, 0.0, 0.0, 0.0];
    }
    let s = (angle / 2.0).sin() / angle;
    [(angle / 2.0).cos(), v[0] * s, v[1] * s, v[2] * s]
}

/// Axis-angle vector of a unit quaternion (angle in [0, pi]).
pub fn axis_angle_from_quat(q: [f64; 4]) -> [f64; 3] {
    let q = if q[0] < 0.0 { [-q[0], -q[1], -q[2], -q[3]] } else { q };
    let s = (q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    if s < 1e-12 {
        return [0.0; 3];
    }
    let angle = 2.0 * s.atan2(q[0]);
    [q[1] / s * angle, q[2] / s * angle, q[3] / s * angle]
}

/// robosuite's `quat2axisangle` on a (w, x, y, z) quaternion, as LIBERO-trained policies read the
/// end effector's orientation: no sign canonicalisation, so the angle runs over [0, 2 pi) and a
/// quaternion and its negative give different vectors (both what the policies were trained on).
pub fn axis_angle_robosuite(q: [f64; 4]) -> [f64; 3] {
    let w = q[0].clamp(-1.0, 1.0);
    let den = (1.0 - w * w).sqrt();
    if den == 0.0 {
        return [0.0; 3];
    }
    let angle = 2.0 * w.acos();
    [q[1] * angle / den, q[2] * angle / den, q[3] * angle / den]
}

/// Normalises a quaternion (identity for a zero one).
pub fn normalize(q: [f64; 4]) -> [f64; 4] {
    let n = (q.iter().map(|c| c * c).sum::<f64>()).sqrt();
    if n < 1e-12 {
        [1.0, 0.0, 0.0, 0.0]
    } else {
        [q[0] / n, q[1] / n, q[2] / n, q[3] / n]
    }
}

/// Heading (rotation about world z) of a quaternion.
pub fn yaw_of(q: [f64; 4]) -> f64 {
    (2.0 * (q[0] * q[3] + q[1] * q[2])).atan2(1.0 - 2.0 * (q[2] * q[2] + q[3] * q[3]))
}

/// Rotation about world z by `yaw`.
pub fn quat_from_yaw(yaw: f64) -> [f64; 4] {
    [(yaw / 2.0).cos(), 0.0, 0.0, (yaw / 2.0).sin()]
}

/// Angle wrapped to (-pi, pi].
pub fn wrap_angle(a: f64) -> f64 {
    let two_pi = 2.0 * std::f64::consts::PI;
    let mut a = a % two_pi;
    if a > std::f64::consts::PI {
        a -= two_pi;
    } else if a <= -std::f64::consts::PI {
        a += two_pi;
    }
    a
}

/// Rotates vector `v` by unit quaternion `q`.
pub fn rotate(q: [f64; 4], v: [f64; 3]) -> [f64; 3] {
    let p = quat_mul(quat_mul(q, [0.0, v[0], v[1], v[2]]), [q[0], -q[1], -q[2], -q[3]]);
    [p[1], p[2], p[3]]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn axis_angle_round_trips_and_yaw_reads_back() {
        for v in [[0.0, 0.0, 0.7], [0.3, -0.2, 0.1], [0.0, 0.0, -2.5]] {
            let back = axis_angle_from_quat(quat_from_axis_angle(v));
            for k in 0..3 {
                assert!((back[k] - v[k]).abs() < 1e-9, "{v:?} -> {back:?}");
            }
        }
        assert!((yaw_of(quat_from_yaw(1.2)) - 1.2).abs() < 1e-12);
        assert!((wrap_angle(3.5) - (3.5 - 2.0 * std::f64::consts::PI)).abs() < 1e-12);
        let r = rotate(quat_from_yaw(std::f64::consts::FRAC_PI_2), [1.0, 0.0, 0.0]);
        assert!((r[1] - 1.0).abs() < 1e-12 && r[0].abs() < 1e-12);
    }
}
