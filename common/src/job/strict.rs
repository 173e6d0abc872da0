//! The serde forms of camera types as a job reads them: [`ViewPath`] and
//! [`Keyframe`] with unknown keys denied, and lists of exactly `N` numbers
//! (the camera module's own serde forms are lenient: they ignore unknown
//! keys, and TOML arrays silently drop extra elements).
//!
//! Invariants:
//! - a strict form converts to the camera type field for field, with the
//!   same defaults (distance [`DEFAULT_ORBIT_DISTANCE`], elevation
//!   [`DEFAULT_ELEVATION_DEG`], up `+y`, 10 frames per key);
//! - a list with too few or too many numbers is an error naming both counts.

use serde::{Deserialize, Deserializer};

use super::{DEFAULT_ELEVATION_DEG, DEFAULT_ORBIT_DISTANCE};
use crate::camera::{Axis, Keyframe, ViewPath};

/// [`ViewPath`]'s serde form with unknown keys denied (the camera module's
/// own form ignores them).
#[derive(Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
enum StrictPath {
    Orbit {
        axis: Axis,
        #[serde(default)]
        start_deg: f32,
        step_deg: f32,
        frames: u32,
        #[serde(default = "default_orbit_distance")]
        distance: f32,
        #[serde(default = "default_elevation")]
        elevation_deg: f32,
    },
    Keyframes {
        keys: Vec<StrictKey>,
    },
}

fn default_orbit_distance() -> f32 {
    DEFAULT_ORBIT_DISTANCE
}

fn default_elevation() -> f32 {
    DEFAULT_ELEVATION_DEG
}

/// [`Keyframe`]'s serde form with unknown keys denied.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct StrictKey {
    eye: Exact<3>,
    #[serde(default)]
    target: Exact<3>,
    #[serde(default = "default_up")]
    up: Exact<3>,
    #[serde(default = "default_key_frames")]
    frames: u32,
    #[serde(default)]
    jump: bool,
}

fn default_up() -> Exact<3> {
    Exact([0.0, 1.0, 0.0])
}

/// `N` numbers, no more and no fewer (serde's own arrays ignore extra
/// elements in TOML, so `[0, 0.5, 7]` would silently lose the 7).
#[derive(Clone, Copy)]
struct Exact<const N: usize>([f32; N]);

impl<const N: usize> Default for Exact<N> {
    fn default() -> Exact<N> {
        Exact([0.0; N])
    }
}

impl<'de, const N: usize> Deserialize<'de> for Exact<N> {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Exact<N>, D::Error> {
        let numbers = Vec::<f32>::deserialize(deserializer)?;
        <[f32; N]>::try_from(numbers.as_slice())
            .map(Exact)
            .map_err(|_| {
                serde::de::Error::custom(format!("expected {N} numbers, found {}", numbers.len()))
            })
    }
}

/// A list of control points of exactly `N` numbers each.
pub(super) fn exact_points<'de, D: Deserializer<'de>, const N: usize>(
    deserializer: D,
) -> Result<Option<Vec<[f32; N]>>, D::Error> {
    let points = Vec::<Exact<N>>::deserialize(deserializer)?;
    Ok(Some(points.into_iter().map(|p| p.0).collect()))
}

fn default_key_frames() -> u32 {
    10
}

pub(super) fn strict_path<'de, D: Deserializer<'de>>(
    deserializer: D,
) -> Result<ViewPath, D::Error> {
    Ok(match StrictPath::deserialize(deserializer)? {
        StrictPath::Orbit {
            axis,
            start_deg,
            step_deg,
            frames,
            distance,
            elevation_deg,
        } => ViewPath::Orbit {
            axis,
            start_deg,
            step_deg,
            frames,
            distance,
            elevation_deg,
        },
        StrictPath::Keyframes { keys } => ViewPath::Keyframes {
            keys: keys
                .into_iter()
                .map(|k| Keyframe {
                    eye: k.eye.0,
                    target: k.target.0,
                    up: k.up.0,
                    frames: k.frames,
                    jump: k.jump,
                })
                .collect(),
        },
    })
}
