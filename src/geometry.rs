//! Frames and the transform chain of docs/model.md (paper eq. 1–6), in f64.
//!
//! A pixel maps to the breast frame by
//! `P_M = T_M'^M(t) · T_R^M' · T_S^R · T_I^S · P_I` with `P_I = [u, v, -p/2, 1]`.
//! Every factor but `T_M'^M(t)` is known per frame, so [`bracket_point`] forms
//! `Q = T_R^M' · T_S^R · T_I^S · P_I` once (tracker magnitudes are ~2000 mm:
//! this product must be f64) and the solvers only rotate and translate `Q`.

use nalgebra::{Matrix3, Matrix4, UnitQuaternion, Vector3, Vector4};

/// Quaternion norms further than this from 1 draw a warning (docs/model.md).
pub const QUAT_NORM_WARN: f64 = 1e-3;
/// Quaternion norms further than this from 1 are rejected (docs/model.md).
pub const QUAT_NORM_REJECT: f64 = 0.05;
/// The largest coordinate a geometry or a tracker translation may have (100 m): a
/// finite but absurd value (1e300 mm) would calibrate into overflow.
pub const MAX_COORDINATE_MM: f64 = 100_000.0;

/// Why a tracker translation is not one (not finite, or beyond ±[`MAX_COORDINATE_MM`]).
pub fn check_translation(t: [f64; 3]) -> Result<(), String> {
    if let Some(v) = t
        .iter()
        .find(|v| !v.is_finite() || v.abs() > MAX_COORDINATE_MM)
    {
        return Err(format!(
            "translation component {} is not within ±{MAX_COORDINATE_MM} mm",
            crate::error::shown_number(*v)
        ));
    }
    Ok(())
}

/// How a pixel maps into the tracked probe body's frame (`T_I^S`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ImageMap {
    /// Eq. 6 with the millimetre-per-pixel reading of the paper's α and β (erratum E2):
    /// `x_S = -k_u (u + c_u)`, `y_S = k_v (v - c_v)`, the pixel at `z_S = -p/2`. It assumes
    /// the probe body's axes are the image's.
    Paper {
        /// `c_u, c_v`: the origin shift in pixels (paper: 19, 19).
        origin_px: [f64; 2],
        /// `p`: probe (beam) thickness in mm; the image plane is `z_S = -p/2`.
        probe_thickness_mm: f64,
    },
    /// A probe calibration's ImageToProbe (PLUS's convention, `sonocal nwire`'s result):
    /// the pixel `(u, v, 0, 1)` maps to the probe body's frame in mm, pixel spacing
    /// included. Checked by [`check_image_to_probe`].
    Matrix(Matrix4<f64>),
}

/// The image's size and its map into the probe body (`T_I^S`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImageGeometry {
    pub width: u32,
    pub height: u32,
    /// `k_u, k_v`: millimetres per pixel along u and v, the detector's pixel size. Given
    /// for [`ImageMap::Paper`]; the lengths of the matrix's first two columns for
    /// [`ImageMap::Matrix`].
    pub mm_per_px: [f64; 2],
    pub map: ImageMap,
}

/// How far an ImageToProbe's columns may be from perpendicular (degrees): a least-squares
/// probe calibration leaves a small shear (`sonocal nwire` on PLUS's recording: 0.09°;
/// PLUS's own result: 0.01°); more is not a probe calibration.
pub const MAX_IMAGE_TO_PROBE_SHEAR_DEG: f64 = 0.5;

/// Why a matrix is not an ImageToProbe: its last row is not `0 0 0 1`, a number is not
/// finite or beyond ±[`MAX_COORDINATE_MM`], a column is empty, two columns are further than
/// [`MAX_IMAGE_TO_PROBE_SHEAR_DEG`] from perpendicular, or it mirrors (a rotation times a
/// positive scale per axis is right-handed).
pub fn check_image_to_probe(m: &Matrix4<f64>) -> Result<(), String> {
    check_affine(m, " (a projective matrix is not a probe calibration)")?;
    let cols: Vec<Vector3<f64>> = (0..3)
        .map(|c| Vector3::new(m[(0, c)], m[(1, c)], m[(2, c)]))
        .collect();
    for (c, v) in cols.iter().enumerate() {
        if v.norm() < 1e-9 {
            return Err(format!(
                "its column {} is zero: the {} axis has no length (a probe calibration scales each axis by its pixel spacing)",
                c + 1,
                ["u", "v", "out-of-plane"][c]
            ));
        }
    }
    for (a, b) in [(0, 1), (0, 2), (1, 2)] {
        let cos = cols[a].dot(&cols[b]) / (cols[a].norm() * cols[b].norm());
        let off = 90.0 - cos.clamp(-1.0, 1.0).acos().to_degrees();
        if off.abs() > MAX_IMAGE_TO_PROBE_SHEAR_DEG {
            return Err(format!(
                "its columns {} and {} are {:.3}° from perpendicular (at most {MAX_IMAGE_TO_PROBE_SHEAR_DEG}°): not a rotation times a scale per axis",
                a + 1,
                b + 1,
                off.abs()
            ));
        }
    }
    if cols[0].cross(&cols[1]).dot(&cols[2]) <= 0.0 {
        return Err(
            "it mirrors (determinant ≤ 0): a rotation times a positive scale per axis keeps the image's u, v and normal right-handed"
                .into(),
        );
    }
    Ok(())
}

impl ImageGeometry {
    /// A geometry from a probe calibration's ImageToProbe, checked by
    /// [`check_image_to_probe`]; the pixel size is the first two columns' lengths.
    pub fn from_matrix(width: u32, height: u32, m: Matrix4<f64>) -> Result<Self, String> {
        check_image_to_probe(&m)?;
        let len = |c: usize| Vector3::new(m[(0, c)], m[(1, c)], m[(2, c)]).norm();
        Ok(ImageGeometry {
            width,
            height,
            mm_per_px: [len(0), len(1)],
            map: ImageMap::Matrix(m),
        })
    }

    /// The paper's eq. 6 geometry.
    pub fn paper(
        width: u32,
        height: u32,
        mm_per_px: [f64; 2],
        origin_px: [f64; 2],
        probe_thickness_mm: f64,
    ) -> Self {
        ImageGeometry {
            width,
            height,
            mm_per_px,
            map: ImageMap::Paper {
                origin_px,
                probe_thickness_mm,
            },
        }
    }

    /// `T_I^S`: eq. 6's (`x_s = -k_u (u + c_u)`, `y_s = k_v (v - c_v)`, z unchanged), or the
    /// probe calibration's matrix.
    pub fn image_to_probe(&self) -> Matrix4<f64> {
        let [ku, kv] = self.mm_per_px;
        match self.map {
            ImageMap::Paper { origin_px, .. } => {
                let [cu, cv] = origin_px;
                Matrix4::new(
                    -ku,
                    0.0,
                    0.0,
                    -ku * cu,
                    0.0,
                    kv,
                    0.0,
                    -kv * cv,
                    0.0,
                    0.0,
                    1.0,
                    0.0,
                    0.0,
                    0.0,
                    0.0,
                    1.0,
                )
            }
            ImageMap::Matrix(m) => m,
        }
    }

    /// The pixel as the map takes it: `[u, v, -p/2, 1]` for eq. 6, `[u, v, 0, 1]` for a matrix.
    pub fn pixel_point(&self, u: f64, v: f64) -> Vector4<f64> {
        match self.map {
            ImageMap::Paper {
                probe_thickness_mm, ..
            } => Vector4::new(u, v, -probe_thickness_mm / 2.0, 1.0),
            ImageMap::Matrix(_) => Vector4::new(u, v, 0.0, 1.0),
        }
    }

    /// The inverse map restricted to the image plane: the pixel `(u, v)` at which a
    /// probe-frame point projects (along the image's normal).
    pub fn probe_to_pixel(&self, p: &Vector3<f64>) -> [f64; 2] {
        let [u, v, _] = self.probe_to_image(p);
        [u, v]
    }

    /// A probe-frame point as `[u, v, d]`: the pixel it projects to and its distance from
    /// the image plane, mm (positive along the image's normal, `z_S` for eq. 6).
    pub fn probe_to_image(&self, p: &Vector3<f64>) -> [f64; 3] {
        match self.map {
            ImageMap::Paper {
                origin_px,
                probe_thickness_mm,
            } => {
                let [ku, kv] = self.mm_per_px;
                let [cu, cv] = origin_px;
                [
                    -p.x / ku - cu,
                    p.y / kv + cv,
                    p.z + probe_thickness_mm / 2.0,
                ]
            }
            ImageMap::Matrix(m) => {
                let inv = m.try_inverse().unwrap_or_else(Matrix4::zeros);
                let q = inv * Vector4::new(p.x, p.y, p.z, 1.0);
                let sz = Vector3::new(m[(0, 2)], m[(1, 2)], m[(2, 2)]).norm();
                [q.x, q.y, q.z * sz]
            }
        }
    }

    /// The beam's thickness when the geometry states one (eq. 6's `p`).
    pub fn beam_thickness_mm(&self) -> Option<f64> {
        match self.map {
            ImageMap::Paper {
                probe_thickness_mm, ..
            } => Some(probe_thickness_mm),
            ImageMap::Matrix(_) => None,
        }
    }
}

/// A rigid pose: unit quaternion `(w, x, y, z)` and translation in mm.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub rotation: UnitQuaternion<f64>,
    pub translation: Vector3<f64>,
}

/// Why a tracker quaternion was refused.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum QuatCheck {
    Ok,
    /// Norm off by more than [`QUAT_NORM_WARN`]: used after normalising, but reported.
    Warn(f64),
    /// Norm off by more than [`QUAT_NORM_REJECT`], or not finite.
    Reject(f64),
}

/// Classifies a quaternion's norm by the rules of docs/model.md.
pub fn check_quaternion(q: [f64; 4]) -> QuatCheck {
    let n = q.iter().map(|c| c * c).sum::<f64>().sqrt();
    if !n.is_finite() || (n - 1.0).abs() > QUAT_NORM_REJECT {
        QuatCheck::Reject(n)
    } else if (n - 1.0).abs() > QUAT_NORM_WARN {
        QuatCheck::Warn(n)
    } else {
        QuatCheck::Ok
    }
}

impl Pose {
    /// From an NDI sample `(w, x, y, z)` + `(tx, ty, tz)`; the quaternion is normalised.
    /// Callers check the norm with [`check_quaternion`] first.
    pub fn from_ndi(q: [f64; 4], t: [f64; 3]) -> Self {
        let quat = nalgebra::Quaternion::new(q[0], q[1], q[2], q[3]);
        Pose {
            rotation: UnitQuaternion::from_quaternion(quat),
            translation: Vector3::new(t[0], t[1], t[2]),
        }
    }

    /// `T_S^R` (eq. 5) as a homogeneous matrix.
    pub fn matrix(&self) -> Matrix4<f64> {
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0)
            .copy_from(self.rotation.to_rotation_matrix().matrix());
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&self.translation);
        m
    }

    /// The pose of a rigid homogeneous matrix (its rotation block re-orthonormalised).
    pub fn from_matrix(m: &Matrix4<f64>) -> Pose {
        let r = m.fixed_view::<3, 3>(0, 0).into_owned();
        Pose {
            rotation: UnitQuaternion::from_matrix(&r),
            translation: Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]),
        }
    }

    pub fn compose(&self, other: &Pose) -> Pose {
        Pose {
            rotation: self.rotation * other.rotation,
            translation: self.rotation * other.translation + self.translation,
        }
    }

    pub fn inverse(&self) -> Pose {
        let r = self.rotation.inverse();
        Pose {
            rotation: r,
            translation: -(r * self.translation),
        }
    }

    pub fn transform_point(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * p + self.translation
    }

    /// Slerp of the rotation and lerp of the translation, `s ∈ [0, 1]`.
    pub fn interpolate(&self, other: &Pose, s: f64) -> Pose {
        // `slerp` takes the short arc; `try_slerp` only fails for antipodal input,
        // which the short-arc sign flip below rules out.
        let mut b = other.rotation;
        if self.rotation.coords.dot(&b.coords) < 0.0 {
            b = UnitQuaternion::new_unchecked(-b.into_inner());
        }
        let rotation = self.rotation.try_slerp(&b, s, 1e-12).unwrap_or(if s < 0.5 {
            self.rotation
        } else {
            b
        });
        Pose {
            rotation,
            translation: self.translation.lerp(&other.translation, s),
        }
    }
}

/// `T_R^M'` (eq. 4): translation by minus the bracket origin measured by the tracker.
pub fn tracker_to_bracket(bracket_origin_in_tracker_mm: [f64; 3]) -> Matrix4<f64> {
    let b = bracket_origin_in_tracker_mm;
    Matrix4::new_translation(&Vector3::new(-b[0], -b[1], -b[2]))
}

/// Where the bracket frame M′ is against the frame the probe's transform maps into (the
/// tracker, or the reference body of a PLUS `ProbeToReference`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Bracket {
    /// Eq. 4: M′ has the tracker's axes, its origin at this point of the tracker (mm).
    Origin([f64; 3]),
    /// A rigid `tracker_to_bracket` matrix (checked by [`check_rigid`]).
    Matrix(Matrix4<f64>),
}

impl Bracket {
    /// `T_R^M'`.
    pub fn tracker_to_bracket(&self) -> Matrix4<f64> {
        match self {
            Bracket::Origin(o) => tracker_to_bracket(*o),
            Bracket::Matrix(m) => *m,
        }
    }

    /// `T_M'^R`, the bracket's pose in the tracker (what a simulator places).
    pub fn bracket_to_tracker(&self) -> Pose {
        match self {
            Bracket::Origin(o) => Pose {
                rotation: UnitQuaternion::identity(),
                translation: Vector3::from(*o),
            },
            Bracket::Matrix(m) => Pose::from_matrix(m).inverse(),
        }
    }
}

/// Why a homogeneous matrix is not an affine map sonocal takes: an entry not finite or
/// beyond ±[`MAX_COORDINATE_MM`], or a last row other than `0 0 0 1` (`why_last` says what a
/// projective one is not).
fn check_affine(m: &Matrix4<f64>, why_last: &str) -> Result<(), String> {
    if let Some(v) = m
        .iter()
        .find(|v| !v.is_finite() || v.abs() > MAX_COORDINATE_MM)
    {
        return Err(format!(
            "holds {}: every entry must be finite and within ±{MAX_COORDINATE_MM}",
            crate::error::shown_number(*v)
        ));
    }
    let last = [m[(3, 0)], m[(3, 1)], m[(3, 2)], m[(3, 3)]];
    if last != [0.0, 0.0, 0.0, 1.0] {
        return Err(format!(
            "its last row is {last:?}, not [0, 0, 0, 1]{why_last}"
        ));
    }
    Ok(())
}

/// Why a matrix is not a rigid motion: not finite or translation beyond
/// ±[`MAX_COORDINATE_MM`], last row not `0 0 0 1`, `RᵀR` further than 1e-3 from the
/// identity, or a mirror.
pub fn check_rigid(m: &Matrix4<f64>) -> Result<(), String> {
    check_affine(m, "")?;
    let r = m.fixed_view::<3, 3>(0, 0).into_owned();
    let off = (r.transpose() * r - Matrix3::identity()).abs().max();
    if off > 1e-3 {
        return Err(format!(
            "is not rigid: RᵀR is {} from the identity (at most 0.001; a scaled or sheared matrix is not a pose)",
            crate::error::shown_number(off)
        ));
    }
    if r.determinant() <= 0.0 {
        return Err("mirrors (determinant ≤ 0): not a pose".into());
    }
    Ok(())
}

/// How the breast rotation of `T_M'^M` is parametrised.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RotationMode {
    /// Eq. 2–3 exactly as printed: `(θ, x, y, z) ∈ [0, π] × [0, 1]³`, quaternion
    /// `(cos θ/2, x sin θ/2, y sin θ/2, z sin θ/2)` not normalised (erratum E3),
    /// so the matrix is a rotation only when `x² + y² + z² = 1`.
    Paper,
    /// A true rotation: the rotation vector `(r_x, r_y, r_z)`, axis × angle, whole sphere.
    Unit,
}

impl RotationMode {
    /// Number of parameters the solvers search over.
    pub fn dims(self) -> usize {
        match self {
            RotationMode::Paper => 4,
            RotationMode::Unit => 3,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            RotationMode::Paper => "paper",
            RotationMode::Unit => "unit",
        }
    }
}

/// The 3×3 block of `T_M'^M` for the given parameters (eq. 2 in `paper` mode,
/// Rodrigues' formula in `unit` mode).
pub fn breast_rotation(mode: RotationMode, params: &[f64]) -> Matrix3<f64> {
    match mode {
        RotationMode::Paper => {
            let (s, c) = (params[0] / 2.0).sin_cos();
            paper_matrix(c, params[1] * s, params[2] * s, params[3] * s)
        }
        RotationMode::Unit => {
            let r = Vector3::new(params[0], params[1], params[2]);
            *nalgebra::Rotation3::new(r).matrix()
        }
    }
}

/// Eq. 2 for a quaternion `(w, a, b, c)` that need not be unit.
pub fn paper_matrix(w: f64, a: f64, b: f64, c: f64) -> Matrix3<f64> {
    Matrix3::new(
        1.0 - 2.0 * b * b - 2.0 * c * c,
        2.0 * a * b - 2.0 * c * w,
        2.0 * a * c + 2.0 * b * w,
        2.0 * a * b + 2.0 * c * w,
        1.0 - 2.0 * a * a - 2.0 * c * c,
        2.0 * b * c - 2.0 * a * w,
        2.0 * a * c - 2.0 * b * w,
        2.0 * b * c + 2.0 * a * w,
        1.0 - 2.0 * a * a - 2.0 * b * b,
    )
}

/// The angle, axis and rotation vector a parameter set stands for. In `paper`
/// mode the axis is reported as solved (not normalised) and the rotation vector
/// is `θ · axis/|axis|`, the rotation the parameters would mean if normalised.
pub fn describe_rotation(mode: RotationMode, params: &[f64]) -> (f64, [f64; 3], [f64; 3]) {
    match mode {
        RotationMode::Paper => {
            let axis = Vector3::new(params[1], params[2], params[3]);
            let n = axis.norm();
            let rv = if n > 0.0 {
                axis * (params[0] / n)
            } else {
                Vector3::zeros()
            };
            (params[0], [axis.x, axis.y, axis.z], [rv.x, rv.y, rv.z])
        }
        RotationMode::Unit => {
            let rv = Vector3::new(params[0], params[1], params[2]);
            let theta = rv.norm();
            let axis = if theta > 0.0 {
                rv / theta
            } else {
                Vector3::z()
            };
            (theta, [axis.x, axis.y, axis.z], [rv.x, rv.y, rv.z])
        }
    }
}

/// `T_M'^M` as a homogeneous matrix.
pub fn bracket_to_breast(rotation: &Matrix3<f64>, translation_mm: [f64; 3]) -> Matrix4<f64> {
    let mut m = Matrix4::identity();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(rotation);
    m[(0, 3)] = translation_mm[0];
    m[(1, 3)] = translation_mm[1];
    m[(2, 3)] = translation_mm[2];
    m
}

/// `T_R^M' · T_S^R · T_I^S`: everything in the chain that is known per frame.
pub fn image_to_bracket(
    geometry: &ImageGeometry,
    probe_pose: &Pose,
    bracket: &Bracket,
) -> Matrix4<f64> {
    bracket.tracker_to_bracket() * probe_pose.matrix() * geometry.image_to_probe()
}

/// `Q = T_R^M' · T_S^R · T_I^S · P_I` for one pixel, in the bracket frame M'.
pub fn bracket_point(
    image_to_bracket: &Matrix4<f64>,
    geometry: &ImageGeometry,
    u: f64,
    v: f64,
) -> Vector3<f64> {
    let q = image_to_bracket * geometry.pixel_point(u, v);
    Vector3::new(q.x, q.y, q.z)
}

/// Angle in radians of the rotation taking `a` to `b` (both proper rotations).
pub fn rotation_angle_between(a: &Matrix3<f64>, b: &Matrix3<f64>) -> f64 {
    let r = a.transpose() * b;
    let c = ((r.trace() - 1.0) / 2.0).clamp(-1.0, 1.0);
    // acos is ill-conditioned near 0; use the skew part for small angles.
    let s = Vector3::new(
        r[(2, 1)] - r[(1, 2)],
        r[(0, 2)] - r[(2, 0)],
        r[(1, 0)] - r[(0, 1)],
    )
    .norm()
        / 2.0;
    s.atan2(c)
}

/// Rotation vector (axis × angle) of a proper rotation matrix.
pub fn rotation_vector(r: &Matrix3<f64>) -> Vector3<f64> {
    nalgebra::Rotation3::from_matrix_unchecked(*r).scaled_axis()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn image_to_probe_keeps_eq6_signs() {
        let g = ImageGeometry::paper(640, 480, [0.1148, 0.1148], [19.0, 19.0], 9.0);
        let p = g.image_to_probe() * g.pixel_point(62.0, 103.0);
        assert!((p.x + 0.1148 * 81.0).abs() < 1e-12);
        assert!((p.y - 0.1148 * 84.0).abs() < 1e-12);
        assert_eq!(p.z, -4.5);
        let back = g.probe_to_pixel(&Vector3::new(p.x, p.y, p.z));
        assert!((back[0] - 62.0).abs() < 1e-9 && (back[1] - 103.0).abs() < 1e-9);
    }

    #[test]
    fn paper_matrix_is_rotation_for_unit_axis() {
        let axis = Vector3::new(0.6, 0.64, 0.48).normalize();
        let theta = 0.3;
        let m = breast_rotation(RotationMode::Paper, &[theta, axis.x, axis.y, axis.z]);
        let u = breast_rotation(
            RotationMode::Unit,
            &[axis.x * theta, axis.y * theta, axis.z * theta],
        );
        assert!((m - u).norm() < 1e-12);
        assert!((m.determinant() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn printed_b_is_not_the_rotation_it_names() {
        // The paper's printed solution B: the axis (0.052, 0.044, 0.011) is far from unit,
        // so eq. 2 is not quite a rotation, and the nearest rotation turns by ~0.5°, not 7.2°.
        let m = breast_rotation(
            RotationMode::Paper,
            &[7.2f64.to_radians(), 0.052, 0.044, 0.011],
        );
        let ortho = (m.transpose() * m - Matrix3::identity()).norm();
        assert!(ortho > 1e-7, "{ortho}");
        let svd = m.svd(true, true);
        let (u, vt) = (svd.u.unwrap(), svd.v_t.unwrap());
        let nearest = u * vt;
        let angle = rotation_angle_between(&Matrix3::identity(), &nearest).to_degrees();
        assert!(angle > 0.3 && angle < 1.0, "{angle}");
    }

    #[test]
    fn quaternion_norm_rules() {
        assert_eq!(check_quaternion([1.0, 0.0, 0.0, 0.0]), QuatCheck::Ok);
        assert!(matches!(
            check_quaternion([1.002, 0.0, 0.0, 0.0]),
            QuatCheck::Warn(_)
        ));
        assert!(matches!(
            check_quaternion([1.06, 0.0, 0.0, 0.0]),
            QuatCheck::Reject(_)
        ));
        assert!(matches!(
            check_quaternion([f64::NAN, 0.0, 0.0, 0.0]),
            QuatCheck::Reject(_)
        ));
    }

    #[test]
    fn interpolation_hits_endpoints_and_midpoint() {
        let a = Pose::from_ndi([1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0]);
        let half = (0.25f64).sin_cos();
        let b = Pose::from_ndi([half.1, 0.0, 0.0, half.0], [10.0, 0.0, -4.0]);
        let m = a.interpolate(&b, 0.5);
        assert!((m.rotation.angle() - 0.25).abs() < 1e-12);
        assert!((m.translation - Vector3::new(5.0, 0.0, -2.0)).norm() < 1e-12);
        assert!((a.interpolate(&b, 1.0).rotation.angle_to(&b.rotation)).abs() < 1e-12);
        // The sign of a quaternion does not change the pose: short arc either way.
        let neg = Pose {
            rotation: UnitQuaternion::new_unchecked(-b.rotation.into_inner()),
            ..b
        };
        assert!((a.interpolate(&neg, 0.5).rotation.angle() - 0.25).abs() < 1e-12);
    }

    #[test]
    fn small_angles_are_accurate() {
        let a = breast_rotation(RotationMode::Unit, &[0.1, 0.2, 0.3]);
        let k = 1.0 + 1e-9;
        let b = breast_rotation(RotationMode::Unit, &[0.1 * k, 0.2 * k, 0.3 * k]);
        let d = rotation_angle_between(&a, &b);
        let expect = (0.14f64).sqrt() * 1e-9;
        assert!((d - expect).abs() < 1e-14, "{d} vs {expect}");
    }
}
