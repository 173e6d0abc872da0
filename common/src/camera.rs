//! Cameras, view paths and the per-pixel ray setup on the global sample
//! lattice.
//!
//! World space puts the volume's centre at the origin with extents
//! `dims * spacing`; voxel space is `[0, dims]` per axis. A ray is
//! `p(t) = origin + dir * t` in voxel space with `t` in world units.
//!
//! Invariants (the global lattice of DESIGN §4):
//! - sample `k` of a ray is at `t = k * dt`, measured from a surface fixed per
//!   frame: the image plane for orthographic rays, the eye for perspective
//!   rays (a sphere around the eye, so every ray steps exactly `dt` and one
//!   opacity correction serves all rays);
//! - [`FrameGeometry::ray`] is a pure function of the frame and the pixel, so
//!   whoever renders a pixel computes the same samples, bit for bit;
//! - sample positions are computed from `k` directly, never accumulated, and
//!   are monotone in `k` on every axis, so a ray visits each cell at most once
//!   and the cells it visits form a front-to-back sequence.

use glam::{IVec3, UVec3, Vec3};
use serde::{Deserialize, Serialize};

/// Orthographic or perspective projection.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Projection {
    /// Parallel rays (the seed's).
    Orthographic,
    /// Rays from an eye point.
    Perspective,
}

/// A camera in world space.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Camera {
    /// Projection.
    pub projection: Projection,
    /// Eye position (for orthographic, where the view comes from).
    pub eye: Vec3,
    /// Point looked at.
    pub target: Vec3,
    /// Up direction (need not be orthogonal to the view).
    pub up: Vec3,
    /// Vertical field of view in degrees (perspective).
    pub fov_y_deg: f32,
    /// Height of the view in world units (orthographic).
    pub ortho_height: f32,
}

impl Camera {
    /// Unit forward, right and up vectors.
    pub fn basis(&self) -> (Vec3, Vec3, Vec3) {
        let forward = (self.target - self.eye).normalize_or(Vec3::NEG_Z);
        let mut right = forward.cross(self.up);
        if right.length_squared() < 1e-12 {
            // Up is parallel to the view: pick any perpendicular.
            right = forward.any_orthonormal_vector();
        }
        let right = right.normalize();
        let up = right.cross(forward);
        (forward, right, up)
    }
}

/// Default orbit distance, in units of the volume's bounding radius.
pub const DEFAULT_ORBIT_DISTANCE: f32 = 2.5;
/// Largest orbit distance or eye coordinate, in bounding radii.
pub const MAX_ORBIT_DISTANCE: f32 = 1e4;
/// Largest image side, pixels.
pub const MAX_IMAGE_SIDE: u32 = 16384;
/// Largest zoom factor.
pub const MAX_ZOOM: f32 = 1e4;
/// Most frames on a view path.
pub const MAX_FRAMES: u32 = 100_000;

/// Errors describing a view.
#[derive(Debug, thiserror::Error, PartialEq)]
#[non_exhaustive]
pub enum CameraError {
    /// The image has no pixels or absurdly many.
    #[error(
        "image size {0} x {1} is invalid: each side must be between 1 and {MAX_IMAGE_SIDE} pixels"
    )]
    BadImage(u32, u32),
    /// A camera parameter is not usable.
    #[error("camera: {0}")]
    Bad(String),
    /// A step is not usable.
    #[error("sampling step {0} is invalid: it must be a finite number between 0.01 and 64 voxels")]
    BadStep(f32),
}

/// The bounding-sphere radius of a volume in world units.
pub fn bounding_radius(dims: UVec3, spacing: Vec3) -> f32 {
    (dims.as_vec3() * spacing).length() * 0.5
}

/// Below this `|cos(elevation)|` an orbit's eye is on its axis (the pole):
/// 1e-5, about 0.0006° from it, where the cross product with the axis is
/// still accurate in f32.
pub const POLE_COS: f32 = 1e-5;

/// What the default view fits in the image (before `zoom`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Framing {
    /// The volume's bounding sphere (radius half the box diagonal), as
    /// ParaView's "reset camera": the whole volume shows at every angle.
    /// The default.
    #[default]
    #[serde(rename = "sphere")]
    BoundingSphere,
    /// A sphere of half the largest extent: the volume's largest side fills
    /// the image height (times the margin), so a cube seen face-on at zoom
    /// 1.02 has one pixel per voxel. Corners and, for elongated volumes,
    /// parts of the subject leave the image at some angles. The framing
    /// before issue 12, kept for benchmarks.
    #[serde(rename = "extent")]
    HalfExtent,
}

impl Framing {
    /// The radius fitted, world units.
    pub fn fit_radius(self, dims: UVec3, spacing: Vec3) -> f32 {
        match self {
            Framing::BoundingSphere => bounding_radius(dims, spacing),
            Framing::HalfExtent => (dims.as_vec3() * spacing).max_element() * 0.5,
        }
    }

    /// Parses `sphere` or `extent`.
    pub fn parse(name: &str) -> Option<Framing> {
        match name {
            "sphere" => Some(Framing::BoundingSphere),
            "extent" => Some(Framing::HalfExtent),
            _ => None,
        }
    }
}

/// Axis of an orbit.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Axis {
    /// The x axis.
    X,
    /// The y axis (the seed's rotation).
    Y,
    /// The z axis.
    Z,
}

impl Axis {
    /// Unit vector.
    pub fn unit(self) -> Vec3 {
        match self {
            Axis::X => Vec3::X,
            Axis::Y => Vec3::Y,
            Axis::Z => Vec3::Z,
        }
    }
}

/// A keyframe of a keyframed path.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Keyframe {
    /// Eye position, in units of the bounding radius from the centre.
    pub eye: [f32; 3],
    /// Target, in the same units.
    #[serde(default)]
    pub target: [f32; 3],
    /// Up vector.
    #[serde(default = "default_up")]
    pub up: [f32; 3],
    /// Frames from this keyframe to the next (the last keyframe's is ignored).
    #[serde(default = "default_frames")]
    pub frames: u32,
    /// Cut straight to the next keyframe instead of interpolating.
    #[serde(default)]
    pub jump: bool,
}

fn default_up() -> [f32; 3] {
    [0.0, 1.0, 0.0]
}

fn default_frames() -> u32 {
    10
}

fn default_distance() -> f32 {
    DEFAULT_ORBIT_DISTANCE
}

/// A camera path through an animation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum ViewPath {
    /// Rotation about an axis through the centre (§3.5.1: 120° in 1° steps).
    Orbit {
        /// Rotation axis.
        axis: Axis,
        /// First angle, degrees (default 0).
        #[serde(default)]
        start_deg: f32,
        /// Angle between frames, degrees.
        step_deg: f32,
        /// Number of frames.
        frames: u32,
        /// Eye distance in bounding radii (default 2.5).
        #[serde(default = "default_distance")]
        distance: f32,
        /// Elevation of the eye above the orbit plane, degrees.
        #[serde(default)]
        elevation_deg: f32,
    },
    /// Interpolated keyframes, with optional jumps.
    Keyframes {
        /// The keyframes.
        keys: Vec<Keyframe>,
    },
}

impl ViewPath {
    /// An orbit about `axis` starting at `start_deg`.
    pub fn orbit(axis: Axis, start_deg: f32, step_deg: f32, frames: u32) -> ViewPath {
        ViewPath::Orbit {
            axis,
            start_deg,
            step_deg,
            frames,
            distance: DEFAULT_ORBIT_DISTANCE,
            elevation_deg: 0.0,
        }
    }

    /// Number of frames on the path.
    pub fn n_frames(&self) -> u32 {
        match self {
            ViewPath::Orbit { frames, .. } => *frames,
            ViewPath::Keyframes { keys } => match keys.split_last() {
                None => 0,
                Some((_, rest)) => {
                    rest.iter()
                        .map(|k| if k.jump { 1 } else { k.frames.max(1) })
                        .sum::<u32>()
                        + 1
                }
            },
        }
    }

    /// Checks the path.
    pub fn validate(&self) -> Result<(), CameraError> {
        match self {
            ViewPath::Orbit {
                step_deg,
                start_deg,
                frames,
                distance,
                elevation_deg,
                ..
            } => {
                if *frames == 0 || *frames > MAX_FRAMES {
                    return Err(CameraError::Bad(format!(
                        "orbit frames {frames}: must be between 1 and {MAX_FRAMES}"
                    )));
                }
                if !(step_deg.is_finite() && start_deg.is_finite() && elevation_deg.is_finite()) {
                    return Err(CameraError::Bad("orbit angles must be finite".into()));
                }
                if !(distance.is_finite() && *distance > 0.0 && *distance < MAX_ORBIT_DISTANCE) {
                    return Err(CameraError::Bad(format!(
                        "orbit distance {distance}: must be positive"
                    )));
                }
            }
            ViewPath::Keyframes { keys } => {
                if keys.is_empty() {
                    return Err(CameraError::Bad(
                        "a keyframe path needs at least one key".into(),
                    ));
                }
                for (i, k) in keys.iter().enumerate() {
                    let all = k.eye.iter().chain(&k.target).chain(&k.up);
                    if !all.clone().all(|x| x.is_finite()) {
                        return Err(CameraError::Bad(format!(
                            "keyframe {i}: values must be finite"
                        )));
                    }
                    if Vec3::from(k.eye) == Vec3::from(k.target) {
                        return Err(CameraError::Bad(format!("keyframe {i}: eye equals target")));
                    }
                }
                if self.n_frames() > MAX_FRAMES {
                    return Err(CameraError::Bad(format!("more than {MAX_FRAMES} frames")));
                }
            }
        }
        Ok(())
    }

    /// The eye, target and up of every frame, in units of the bounding
    /// radius around the volume centre.
    pub fn poses(&self) -> Vec<(Vec3, Vec3, Vec3)> {
        match self {
            ViewPath::Orbit {
                axis,
                start_deg,
                step_deg,
                frames,
                distance,
                elevation_deg,
            } => (0..*frames)
                .map(|i| {
                    let angle = (start_deg + step_deg * i as f32).to_radians();
                    let elev = elevation_deg.to_radians();
                    let (s, c) = angle.sin_cos();
                    let (a, b) = (elev.cos(), elev.sin());
                    // In the orbit plane, then lifted along the axis.
                    let eye = match axis {
                        Axis::Y => Vec3::new(s * a, b, c * a),
                        Axis::X => Vec3::new(b, c * a, s * a),
                        Axis::Z => Vec3::new(c * a, s * a, b),
                    } * *distance;
                    // The orbit's horizontal direction at this angle.
                    let horizontal = match axis {
                        Axis::Y => Vec3::new(s, 0.0, c),
                        Axis::X => Vec3::new(0.0, c, s),
                        Axis::Z => Vec3::new(c, s, 0.0),
                    };
                    // On the axis (elevation ±90°) the axis cannot be "up":
                    // take the limit of the view's up as the elevation
                    // approaches the pole at this angle, `-sign(elev) *
                    // horizontal`, so pole frames still turn with the angle.
                    // `a` is about -4e-8 there in f32, not 0.
                    let up = if a.abs() < POLE_COS {
                        -horizontal * b.signum()
                    } else {
                        axis.unit()
                    };
                    (eye, Vec3::ZERO, up)
                })
                .collect(),
            ViewPath::Keyframes { keys } => {
                let mut out = Vec::new();
                for pair in keys.windows(2) {
                    let (a, b) = (&pair[0], &pair[1]);
                    let n = if a.jump { 1 } else { a.frames.max(1) };
                    for i in 0..n {
                        let t = i as f32 / n as f32;
                        let lerp = |x: [f32; 3], y: [f32; 3]| Vec3::from(x).lerp(Vec3::from(y), t);
                        out.push((
                            lerp(a.eye, b.eye),
                            lerp(a.target, b.target),
                            lerp(a.up, b.up),
                        ));
                    }
                }
                if let Some(last) = keys.last() {
                    out.push((last.eye.into(), last.target.into(), last.up.into()));
                }
                out
            }
        }
    }

    /// Cameras for every frame of the path around a volume, with the
    /// default framing ([`Framing::BoundingSphere`]: the whole volume at
    /// every angle; `zoom` above 1 narrows the view). The framing depends
    /// only on dims and spacing, never on cells or the transfer function, so
    /// every renderer derives the same cameras.
    pub fn cameras(
        &self,
        dims: UVec3,
        spacing: Vec3,
        projection: Projection,
        zoom: f32,
    ) -> Vec<Camera> {
        self.cameras_framed(dims, spacing, projection, zoom, Framing::default())
    }

    /// As [`ViewPath::cameras`] with an explicit framing.
    pub fn cameras_framed(
        &self,
        dims: UVec3,
        spacing: Vec3,
        projection: Projection,
        zoom: f32,
        framing: Framing,
    ) -> Vec<Camera> {
        let fit = framing.fit_radius(dims, spacing);
        self.cameras_fit(dims, spacing, projection, zoom, fit)
    }

    /// As [`ViewPath::cameras`], framing a sphere of `fit_radius` (world
    /// units) about the centre. Eye distances stay in units of the bounding
    /// radius.
    pub fn cameras_fit(
        &self,
        dims: UVec3,
        spacing: Vec3,
        projection: Projection,
        zoom: f32,
        fit_radius: f32,
    ) -> Vec<Camera> {
        let radius = bounding_radius(dims, spacing);
        let fit = if fit_radius.is_finite() && fit_radius > 0.0 {
            fit_radius.min(radius)
        } else {
            radius
        };
        self.poses()
            .into_iter()
            .map(|(eye, target, up)| {
                let eye = eye * radius;
                let target = target * radius;
                let dist = (eye - target).length().max(1e-6);
                // Fit the sphere: a little margin around it.
                let half_angle = (fit / dist).clamp(-1.0, 1.0).asin();
                let fov = if dist > fit {
                    (2.0 * half_angle).to_degrees() * 1.08 / zoom
                } else {
                    90.0 / zoom
                };
                Camera {
                    projection,
                    eye,
                    target,
                    up,
                    fov_y_deg: fov.clamp(0.01, 170.0),
                    ortho_height: 2.0 * fit * 1.02 / zoom,
                }
            })
            .collect()
    }
}

/// Ray geometry shared by all pixels of one frame, in voxel space.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FrameGeometry {
    /// Projection.
    pub projection: Projection,
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Volume dims in voxels.
    pub dims: UVec3,
    /// Step between samples, world units.
    pub dt: f32,
    /// Step in voxel lengths (of the smallest spacing), for opacity correction.
    pub step_voxels: f32,
    /// Orthographic: voxel-space origin of pixel (0, 0)'s ray. Perspective: the eye.
    origin: Vec3,
    /// Voxel-space offset per pixel to the right (orthographic) or the world
    /// direction change per pixel (perspective).
    right_px: Vec3,
    /// As `right_px`, per pixel downwards.
    down_px: Vec3,
    /// World forward (unit).
    forward: Vec3,
    /// Reciprocal spacing: world vector to voxel-space vector.
    inv_spacing: Vec3,
    /// Forward in voxel space.
    forward_voxel: Vec3,
    /// World view direction (unit), for shading.
    pub view_dir: Vec3,
    /// World right vector, for camera-relative lights.
    pub right: Vec3,
    /// World up vector, for camera-relative lights.
    pub up: Vec3,
}

/// One ray: where it starts, where it goes and which samples it takes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RaySetup {
    /// Voxel-space point at `t = 0`.
    pub origin: Vec3,
    /// Voxel-space displacement per world unit of `t`.
    pub dir: Vec3,
    /// First sample index inside the volume box.
    pub k_first: u32,
    /// One past the last sample index inside the box.
    pub k_end: u32,
    /// `1 / dir` per axis (infinite where `dir` is 0): traversal uses it for
    /// first guesses of box exits, which it then checks exactly, so it never
    /// decides which samples are taken.
    pub inv_dir: Vec3,
}

/// `floor(x)` as an integer without a libm call; exact for |x| < 2^24,
/// which every voxel-space position satisfies.
#[inline(always)]
pub fn floor_i32(x: f32) -> i32 {
    let t = x as i32;
    t - i32::from((t as f32) > x)
}

/// [`floor_i32`] on each component.
#[inline(always)]
pub fn floor_ivec3(v: Vec3) -> IVec3 {
    IVec3::new(floor_i32(v.x), floor_i32(v.y), floor_i32(v.z))
}

impl RaySetup {
    /// Voxel-space position of sample `k` (never accumulated: see the module docs).
    #[inline(always)]
    pub fn position(&self, k: u32, dt: f32) -> Vec3 {
        self.origin + self.dir * (k as f32 * dt)
    }

    /// Integer voxel holding sample `k`.
    #[inline(always)]
    pub fn voxel(&self, k: u32, dt: f32) -> IVec3 {
        floor_ivec3(self.position(k, dt))
    }

    /// Number of samples.
    pub fn n_samples(&self) -> u32 {
        self.k_end.saturating_sub(self.k_first)
    }
}

impl FrameGeometry {
    /// The view direction in voxel space (orthographic rays' direction).
    pub fn voxel_forward(&self) -> Vec3 {
        self.forward_voxel
    }

    /// The eye in voxel space (perspective rays' origin).
    pub fn voxel_eye(&self) -> Vec3 {
        self.origin
    }

    /// Derives the frame's ray geometry. `step_voxels` is the sampling step in
    /// voxel lengths of the smallest spacing.
    pub fn new(
        camera: &Camera,
        width: u32,
        height: u32,
        dims: UVec3,
        spacing: Vec3,
        step_voxels: f32,
    ) -> Result<FrameGeometry, CameraError> {
        if width == 0 || height == 0 || width > MAX_IMAGE_SIDE || height > MAX_IMAGE_SIDE {
            return Err(CameraError::BadImage(width, height));
        }
        if !(step_voxels.is_finite() && (0.01..=64.0).contains(&step_voxels)) {
            return Err(CameraError::BadStep(step_voxels));
        }
        let finite = camera.eye.is_finite() && camera.target.is_finite() && camera.up.is_finite();
        if !finite || camera.eye == camera.target {
            return Err(CameraError::Bad(
                "eye and target must be finite and distinct".into(),
            ));
        }
        let (forward, right, up) = camera.basis();
        let inv_spacing = spacing.recip();
        let half_dims = dims.as_vec3() * 0.5;
        let to_voxel = |w: Vec3| w * inv_spacing + half_dims;
        let dt = step_voxels * spacing.min_element();
        let (origin, right_px, down_px) = match camera.projection {
            Projection::Orthographic => {
                if !(camera.ortho_height.is_finite() && camera.ortho_height > 0.0) {
                    return Err(CameraError::Bad(
                        "orthographic height must be positive".into(),
                    ));
                }
                let px = camera.ortho_height / height as f32;
                // The image plane sits one bounding radius behind the target,
                // outside the volume whatever the zoom.
                let radius = bounding_radius(dims, spacing);
                let centre = camera.target - forward * radius;
                let corner =
                    centre - right * (px * width as f32 * 0.5) + up * (px * height as f32 * 0.5);
                (
                    to_voxel(corner),
                    right * px * inv_spacing,
                    -up * px * inv_spacing,
                )
            }
            Projection::Perspective => {
                if !(camera.fov_y_deg.is_finite()
                    && camera.fov_y_deg > 0.0
                    && camera.fov_y_deg < 179.0)
                {
                    return Err(CameraError::Bad(
                        "perspective field of view must be in (0, 179) degrees".into(),
                    ));
                }
                let half_h = (camera.fov_y_deg.to_radians() * 0.5).tan();
                let px = 2.0 * half_h / height as f32;
                (to_voxel(camera.eye), right * px, -up * px)
            }
        };
        Ok(FrameGeometry {
            projection: camera.projection,
            width,
            height,
            dims,
            dt,
            step_voxels,
            origin,
            right_px,
            down_px,
            forward,
            inv_spacing,
            forward_voxel: forward * inv_spacing,
            view_dir: forward,
            right,
            up,
        })
    }

    /// The ray through pixel (x, y)'s centre, or `None` when it misses the
    /// volume box.
    pub fn ray(&self, x: u32, y: u32) -> Option<RaySetup> {
        let fx = x as f32 + 0.5;
        let fy = y as f32 + 0.5;
        let (origin, dir) = match self.projection {
            Projection::Orthographic => (
                self.origin + self.right_px * fx + self.down_px * fy,
                self.forward_voxel,
            ),
            Projection::Perspective => {
                let w = (self.forward
                    + self.right_px * (fx - self.width as f32 * 0.5)
                    + self.down_px * (fy - self.height as f32 * 0.5))
                    .normalize();
                (self.origin, w * self.inv_spacing)
            }
        };
        let (t0, t1) = box_interval(origin, dir, self.dims.as_vec3())?;
        let t0 = t0.max(0.0);
        if t1 < t0 {
            return None;
        }
        let k_first = (t0 / self.dt).ceil();
        let k_last = (t1 / self.dt).floor();
        if k_first.partial_cmp(&k_last).is_none_or(|o| o.is_gt()) || k_last > 16_000_000.0 {
            return None;
        }
        Some(RaySetup {
            origin,
            dir,
            k_first: k_first as u32,
            k_end: k_last as u32 + 1,
            inv_dir: dir.recip(),
        })
    }
}

/// Parameter interval where `origin + dir * t` lies in `[0, size]`.
fn box_interval(origin: Vec3, dir: Vec3, size: Vec3) -> Option<(f32, f32)> {
    let mut t0 = f32::NEG_INFINITY;
    let mut t1 = f32::INFINITY;
    for a in 0..3 {
        let (o, d, s) = (origin[a], dir[a], size[a]);
        if d == 0.0 {
            if o < 0.0 || o > s {
                return None;
            }
        } else {
            let inv = 1.0 / d;
            let (mut ta, mut tb) = ((0.0 - o) * inv, (s - o) * inv);
            if ta > tb {
                std::mem::swap(&mut ta, &mut tb);
            }
            t0 = t0.max(ta);
            t1 = t1.min(tb);
        }
    }
    (t0 <= t1).then_some((t0, t1))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn geometry(projection: Projection, angle: f32) -> FrameGeometry {
        let dims = UVec3::new(32, 24, 16);
        let path = ViewPath::orbit(Axis::Y, angle, 1.0, 1);
        let cam = path.cameras(dims, Vec3::ONE, projection, 1.0)[0];
        FrameGeometry::new(&cam, 40, 30, dims, Vec3::ONE, 1.0).unwrap()
    }

    #[test]
    fn samples_stay_inside_the_box() {
        for projection in [Projection::Orthographic, Projection::Perspective] {
            for angle in [0.0, 33.0, 90.0, 181.0] {
                let g = geometry(projection, angle);
                let mut hits = 0;
                for y in 0..g.height {
                    for x in 0..g.width {
                        let Some(r) = g.ray(x, y) else { continue };
                        hits += 1;
                        for k in [r.k_first, r.k_end - 1] {
                            let p = r.position(k, g.dt);
                            let size = g.dims.as_vec3();
                            assert!(
                                p.cmpge(Vec3::splat(-1e-3)).all() && p.cmple(size + 1e-3).all(),
                                "{p}"
                            );
                        }
                    }
                }
                assert!(hits > 100, "{projection:?} {angle}: {hits}");
            }
        }
    }

    #[test]
    fn positions_are_monotone_per_axis() {
        let g = geometry(Projection::Perspective, 37.0);
        let r = g.ray(17, 13).unwrap();
        let mut prev = r.position(r.k_first, g.dt);
        for k in r.k_first + 1..r.k_end {
            let p = r.position(k, g.dt);
            for a in 0..3 {
                if r.dir[a] >= 0.0 {
                    assert!(p[a] >= prev[a]);
                } else {
                    assert!(p[a] <= prev[a]);
                }
            }
            prev = p;
        }
    }

    #[test]
    fn keyframes_count_and_jump() {
        let keys = vec![
            Keyframe {
                eye: [0.0, 0.0, 3.0],
                target: [0.0; 3],
                up: [0.0, 1.0, 0.0],
                frames: 4,
                jump: false,
            },
            Keyframe {
                eye: [3.0, 0.0, 0.0],
                target: [0.0; 3],
                up: [0.0, 1.0, 0.0],
                frames: 4,
                jump: true,
            },
            Keyframe {
                eye: [0.0, 3.0, 0.1],
                target: [0.0; 3],
                up: [0.0, 1.0, 0.0],
                frames: 1,
                jump: false,
            },
        ];
        let path = ViewPath::Keyframes { keys };
        path.validate().unwrap();
        let poses = path.poses();
        assert_eq!(poses.len() as u32, path.n_frames());
        assert_eq!(poses.len(), 6);
        assert_eq!(poses[4].0, Vec3::new(3.0, 0.0, 0.0));
        assert_eq!(poses[5].0, Vec3::new(0.0, 3.0, 0.1));
    }

    #[test]
    fn rejects_bad_views() {
        let cam = ViewPath::orbit(Axis::Y, 0.0, 1.0, 1).cameras(
            UVec3::splat(8),
            Vec3::ONE,
            Projection::Perspective,
            1.0,
        )[0];
        assert!(FrameGeometry::new(&cam, 0, 10, UVec3::splat(8), Vec3::ONE, 1.0).is_err());
        assert!(FrameGeometry::new(&cam, 10, 10, UVec3::splat(8), Vec3::ONE, 0.0).is_err());
        assert!(FrameGeometry::new(&cam, 10, 10, UVec3::splat(8), Vec3::ONE, f32::NAN).is_err());
        assert!(ViewPath::orbit(Axis::Y, 0.0, 1.0, 0).validate().is_err());
    }

    fn orbit_basis(axis: Axis, angle: f32, elevation_deg: f32) -> (Vec3, Vec3, Vec3) {
        let path = ViewPath::Orbit {
            axis,
            start_deg: angle,
            step_deg: 1.0,
            frames: 1,
            distance: 2.5,
            elevation_deg,
        };
        let cam = path.cameras(UVec3::splat(16), Vec3::ONE, Projection::Orthographic, 1.0)[0];
        cam.basis()
    }

    #[test]
    fn i12_the_pole_is_the_limit_of_the_orbit() {
        for axis in [Axis::X, Axis::Y, Axis::Z] {
            for angle in [0.0f32, 30.0, 200.0, -75.0] {
                for (near, pole) in [(89.9f32, 90.0f32), (-89.9, -90.0)] {
                    let a = orbit_basis(axis, angle, near);
                    let b = orbit_basis(axis, angle, pole);
                    for (u, v) in [(a.0, b.0), (a.1, b.1), (a.2, b.2)] {
                        assert!(
                            u.distance(v) < 0.01,
                            "{axis:?} {angle}° at {near}° vs {pole}°: {u} vs {v}"
                        );
                    }
                }
                // Frames at the pole turn with the orbit angle.
                let a = orbit_basis(axis, angle, 90.0);
                let b = orbit_basis(axis, angle + 10.0, 90.0);
                let turned = a.1.angle_between(b.1).to_degrees();
                assert!((turned - 10.0).abs() < 0.01, "{axis:?} {angle}°: {turned}");
            }
        }
    }

    /// The eight corners of the box, in image units (-1..1 fills the image
    /// height), seen by `cam`.
    fn corners_in_image(cam: &Camera, dims: UVec3) -> Vec<(f32, f32)> {
        let (forward, right, up) = cam.basis();
        let half = dims.as_vec3() * 0.5;
        (0..8)
            .map(|i| {
                let sign = Vec3::new(
                    if i & 1 == 0 { -1.0 } else { 1.0 },
                    if i & 2 == 0 { -1.0 } else { 1.0 },
                    if i & 4 == 0 { -1.0 } else { 1.0 },
                );
                let p = half * sign - cam.eye;
                match cam.projection {
                    Projection::Orthographic => {
                        let h = cam.ortho_height * 0.5;
                        (p.dot(right) / h, p.dot(up) / h)
                    }
                    Projection::Perspective => {
                        let t = (cam.fov_y_deg.to_radians() * 0.5).tan();
                        let z = p.dot(forward);
                        (p.dot(right) / z / t, p.dot(up) / z / t)
                    }
                }
            })
            .collect()
    }

    #[test]
    fn i12_the_default_framing_shows_the_whole_volume() {
        // colin27's grid, whose face left the 90° frame with the old framing.
        let dims = UVec3::new(181, 217, 181);
        let inside = |cam: &Camera| {
            corners_in_image(cam, dims)
                .iter()
                .all(|&(x, y)| x.abs() <= 1.0 && y.abs() <= 1.0)
        };
        for projection in [Projection::Orthographic, Projection::Perspective] {
            for elevation_deg in [0.0, 20.0, 90.0] {
                let path = ViewPath::Orbit {
                    axis: Axis::Y,
                    start_deg: 0.0,
                    step_deg: 15.0,
                    frames: 24,
                    distance: 2.5,
                    elevation_deg,
                };
                for cam in path.cameras(dims, Vec3::ONE, projection, 1.0) {
                    assert!(inside(&cam), "{projection:?} {elevation_deg}°: {cam:?}");
                }
            }
        }
        // The old framing, still there on request, clips the box's corners
        // at 45° in both projections.
        for projection in [Projection::Orthographic, Projection::Perspective] {
            let oblique = ViewPath::orbit(Axis::Y, 45.0, 1.0, 1).cameras_framed(
                dims,
                Vec3::ONE,
                projection,
                1.0,
                Framing::HalfExtent,
            )[0];
            assert!(!inside(&oblique), "{projection:?}");
        }
        // At zoom 1.02 it has one pixel per voxel of the largest side.
        let cube = ViewPath::orbit(Axis::Y, 0.0, 1.0, 1).cameras_framed(
            UVec3::splat(256),
            Vec3::ONE,
            Projection::Orthographic,
            1.02,
            Framing::HalfExtent,
        )[0];
        assert_eq!(cube.ortho_height, 256.0);
        assert_eq!(Framing::parse("sphere"), Some(Framing::default()));
        assert_eq!(Framing::parse("extent"), Some(Framing::HalfExtent));
        assert_eq!(Framing::parse("box"), None);
    }
}
