//! Tests of `paravol bench accuracy`: the sweep, a tiny end-to-end run and
//! the choice of reference frames.

use super::*;
use paravol_common::camera::Axis;

#[test]
fn sweep_varies_one_knob_at_a_time() {
    let settings = sweep();
    let base = &settings[0];
    assert_eq!(base.kind, Kind::Default);
    assert_eq!(
        settings.iter().filter(|s| s.kind == Kind::Control).count(),
        1
    );
    for (i, s) in settings.iter().enumerate() {
        for t in settings[i + 1..].iter().filter(|t| t.kind != Kind::Control) {
            assert!(!s.same_as(t), "{} repeats {}", t.name, s.name);
        }
        if s.kind == Kind::Knob {
            let r = &s.render;
            let d = &base.render;
            let changed = [
                r.interp != d.interp,
                r.step_voxels != d.step_voxels,
                r.shading != d.shading,
                r.early_termination != d.early_termination,
                r.quality != d.quality,
                s.cell != base.cell,
                s.tile != base.tile,
            ];
            assert_eq!(changed.iter().filter(|c| **c).count(), 1, "{}", s.name);
        }
    }
    let names: Vec<&str> = settings.iter().map(|s| s.name.as_str()).collect();
    for want in [
        "step 2",
        "step 0.25",
        "nearest",
        "no shading",
        "ET 0.95",
        "preclassified",
        "cell 8",
    ] {
        assert!(names.contains(&want), "{want} missing from {names:?}");
    }
}

#[test]
fn a_tiny_scene_runs_end_to_end() {
    let frames = 2;
    let options = Options {
        quick: true,
        frames,
        warmup: 0,
        reference_frames: 1,
        reference_step_voxels: REFERENCE_STEP,
        ties: Ties {
            time_rel: 0.02,
            psnr_db: PSNR_TIE_DB,
        },
        threads: 1,
        path: ViewPath::orbit(Axis::Y, 10.0, 1.0, frames),
        zoom: 1.02,
    };
    let result = run_scene(&Scene::procedural("simple", 16), &sweep(), &options).unwrap();
    let default = result.default_result().unwrap();
    assert!(
        default.psnr_db.is_finite() && default.psnr_db > 20.0,
        "{default:?}"
    );
    for r in &result.settings {
        assert_eq!(r.ms_per_frame.n, frames as usize);
        // Cell and tile size never change a pixel.
        let same_pixels = r.setting.render == default.setting.render;
        if same_pixels {
            assert_eq!(r.psnr_db, default.psnr_db, "{}", r.setting.name);
        }
        if r.setting.kind == Kind::Control {
            assert!(!r.on_front && r.dominated_by.is_empty());
        }
    }
    assert!(result.settings.iter().any(|r| r.on_front));
    let finer = result
        .settings
        .iter()
        .find(|r| r.setting.name == "step 0.25")
        .unwrap();
    assert!(finer.psnr_db > default.psnr_db, "{finer:?} vs {default:?}");
    let dir = std::env::temp_dir().join(format!("paravol-accuracy-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    chart(&result, &dir.join("simple16")).unwrap();
    assert!(dir.join("simple16.png").is_file() && dir.join("simple16.svg").is_file());
}

#[test]
fn reference_frames_spread_over_the_orbit() {
    assert_eq!(reference_indices(12, 3), vec![0, 5, 11]);
    assert_eq!(reference_indices(3, 1), vec![0]);
    assert_eq!(reference_indices(2, 3), vec![0, 1]);
    assert_eq!(reference_indices(1, 3), vec![0]);
}
