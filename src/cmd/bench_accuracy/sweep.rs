//! The settings `paravol bench accuracy` measures: the default, each knob
//! varied alone, a few combined corners and a control.
//!
//! Invariant: no two measured settings are equal (the control excepted), and
//! each knob setting differs from the default in exactly one knob (tested).

use paravol_common::cell::DEFAULT_CELL_SIZE;
use paravol_common::render::sample::Interp;
use paravol_common::render::{Quality, RenderSettings};
use paravol_common::tile::DEFAULT_TILE_SIZE;
use serde::Serialize;

/// How a setting relates to the default.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub(super) enum Kind {
    /// The default (`RenderSettings::default()`, default cell and tile).
    Default,
    /// One knob changed from the default.
    Knob,
    /// Several knobs changed together.
    Corner,
    /// The default measured a second time: not a point of the chart or the
    /// front, only a gauge of timing noise.
    Control,
}

/// One point of the sweep: the render settings plus the execution
/// parameters that change speed but, by the determinism invariant, never a
/// pixel.
#[derive(Debug, Clone, Serialize)]
pub(super) struct Setting {
    pub(super) name: String,
    pub(super) kind: Kind,
    pub(super) render: RenderSettings,
    pub(super) cell: u32,
    pub(super) tile: u32,
}

impl Setting {
    pub(super) fn default_setting() -> Setting {
        Setting {
            name: "default".into(),
            kind: Kind::Default,
            render: RenderSettings::default(),
            cell: DEFAULT_CELL_SIZE,
            tile: DEFAULT_TILE_SIZE,
        }
    }

    pub(super) fn same_as(&self, other: &Setting) -> bool {
        self.render == other.render && self.cell == other.cell && self.tile == other.tile
    }

    /// "trilinear, step 1, shading, ET 0.99, cell 16, tile 16" (and the
    /// quality when it is not exact).
    pub(super) fn describe(&self) -> String {
        let r = &self.render;
        format!(
            "{}{}, step {}, {}, ET {}, cell {}, tile {}",
            if r.quality == Quality::Exact {
                String::new()
            } else {
                format!("{}, ", r.quality.name())
            },
            interp_name(r.interp),
            r.step_voxels,
            if r.shading.is_some() {
                "shading"
            } else {
                "no shading"
            },
            et_name(r.early_termination),
            self.cell,
            self.tile
        )
    }
}

pub(super) fn interp_name(interp: Interp) -> &'static str {
    match interp {
        Interp::Nearest => "nearest",
        Interp::Trilinear => "trilinear",
    }
}

pub(super) fn et_name(threshold: f32) -> String {
    if threshold >= 1.0 {
        "off".into()
    } else {
        threshold.to_string()
    }
}

/// The sweep: the default first, then each knob alone, then the corners.
/// Variants equal to the default, or to an earlier variant, are dropped.
pub(super) fn sweep() -> Vec<Setting> {
    let base = Setting::default_setting();
    let mut out = vec![base.clone()];
    let mut add = |kind: Kind, name: String, change: &dyn Fn(&mut Setting)| {
        let mut s = base.clone();
        change(&mut s);
        s.name = name;
        s.kind = kind;
        if !out.iter().any(|o| o.same_as(&s)) {
            out.push(s);
        }
    };
    for step in [2.0f32, 1.0, 0.5, 0.25] {
        add(Kind::Knob, format!("step {step}"), &|s| {
            s.render.step_voxels = step;
        });
    }
    for interp in [Interp::Nearest, Interp::Trilinear] {
        add(Kind::Knob, interp_name(interp).into(), &|s| {
            s.render.interp = interp;
        });
    }
    let shading = base.render.shading.clone().unwrap_or_default();
    add(Kind::Knob, "no shading".into(), &|s| {
        s.render.shading = None
    });
    add(Kind::Knob, "shading".into(), &|s| {
        s.render.shading = Some(shading.clone());
    });
    for threshold in [0.95f32, 0.99, 1.0] {
        add(Kind::Knob, format!("ET {}", et_name(threshold)), &|s| {
            s.render.early_termination = threshold;
        });
    }
    for quality in Quality::ALL {
        add(Kind::Knob, quality.name().into(), &|s| {
            s.render.quality = quality;
        });
    }
    for cell in [8u32, 16, 32] {
        add(Kind::Knob, format!("cell {cell}"), &|s| s.cell = cell);
    }
    for tile in [8u32, 16, 32] {
        add(Kind::Knob, format!("tile {tile}"), &|s| s.tile = tile);
    }
    let corner = |interp, step, shade: bool, threshold, quality| {
        let shading = shading.clone();
        move |s: &mut Setting| {
            s.render.quality = quality;
            s.render.interp = interp;
            s.render.step_voxels = step;
            s.render.shading = shade.then(|| shading.clone());
            s.render.early_termination = threshold;
        }
    };
    let corners = [
        (
            "fastest: nearest, step 2, no shading, ET 0.95",
            corner(Interp::Nearest, 2.0, false, 0.95, Quality::Exact),
        ),
        (
            "fast: nearest, step 2, ET 0.95",
            corner(Interp::Nearest, 2.0, true, 0.95, Quality::Exact),
        ),
        (
            "fast: step 2, ET 0.95",
            corner(Interp::Trilinear, 2.0, true, 0.95, Quality::Exact),
        ),
        (
            "fast preclassified: step 2, ET 0.95",
            corner(Interp::Trilinear, 2.0, true, 0.95, Quality::Preclassified),
        ),
        (
            "accurate: step 0.5, ET off",
            corner(Interp::Trilinear, 0.5, true, 1.0, Quality::Exact),
        ),
        (
            "accurate preclassified: step 0.5, ET off",
            corner(Interp::Trilinear, 0.5, true, 1.0, Quality::Preclassified),
        ),
        (
            "accurate: step 0.25, ET off",
            corner(Interp::Trilinear, 0.25, true, 1.0, Quality::Exact),
        ),
    ];
    for (name, change) in &corners {
        add(Kind::Corner, (*name).into(), change);
    }
    // The default once more, as a control: the difference between its
    // time and the default's is the measurement's noise.
    out.push(Setting {
        name: "default again (control)".into(),
        kind: Kind::Control,
        ..base.clone()
    });
    out
}
