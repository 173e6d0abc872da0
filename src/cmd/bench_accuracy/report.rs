//! The outputs of `paravol bench accuracy`: one chart per scene and the
//! table on stdout.

use std::path::Path;

use anyhow::Result;

use super::{Kind, Report, SceneResult, Setting, SettingResult, TARGET_PSNR_DB};
use crate::chart::{Chart, Series, SeriesLabelPosition};
use crate::output;
use paravol_common::stats::front_line;

/// Writes `stem.png` and `stem.svg`: every setting, the front, the default.
pub(super) fn chart(result: &SceneResult, stem: &Path) -> Result<()> {
    let mut chart = Chart::new(
        &result.title,
        "median ms/frame",
        "PSNR against the reference (dB)",
    );
    // Slow and inaccurate, the lower right is dominated and empty.
    chart.legend_position = SeriesLabelPosition::LowerRight;
    let shown: Vec<&SettingResult> = result
        .settings
        .iter()
        .filter(|r| r.setting.kind != Kind::Control)
        .collect();
    let points: Vec<(f64, f64)> = shown
        .iter()
        .map(|r| (r.ms_per_frame.median, r.psnr_db))
        .collect();
    let on_front: Vec<bool> = shown.iter().map(|r| r.on_front).collect();
    let labels: Vec<String> = shown.iter().map(|r| short_label(&r.setting)).collect();
    chart
        .series
        .push(Series::scatter("setting", points.clone()).labelled(labels));
    chart
        .series
        .push(Series::line("Pareto front", front_line(&points, &on_front)));
    if let Some(d) = result.default_result() {
        chart.series.push(
            Series::scatter(
                &format!("default ({})", d.setting.describe()),
                vec![(d.ms_per_frame.median, d.psnr_db)],
            )
            .rings(9),
        );
    }
    let (lo, hi) = points
        .iter()
        .filter(|p| p.0.is_finite() && p.0 > 0.0)
        .fold((f64::INFINITY, 0.0f64), |(lo, hi), p| {
            (lo.min(p.0), hi.max(p.0))
        });
    if lo.is_finite() && result.name.starts_with("capsid") {
        chart.series.push(Series::line(
            &format!("{TARGET_PSNR_DB} dB (DESIGN §7 target on capsid)"),
            vec![(lo, TARGET_PSNR_DB), (hi, TARGET_PSNR_DB)],
        ));
    }
    chart.write(stem)
}

/// The label beside a point: the corners' names lose their description.
fn short_label(s: &Setting) -> String {
    match s.kind {
        Kind::Default => "default".into(),
        Kind::Knob | Kind::Control => s.name.clone(),
        Kind::Corner => s.name.replace(", ", " "),
    }
}

pub(super) fn print_table(report: &Report, out: &Path) {
    let o = &report.options;
    if o.quick {
        output::line("QUICK RUN: half-size scenes and few frames; timings are noisy.");
    }
    output::line(&format!("default = {}", report.default));
    for scene in &report.scenes {
        output::line("");
        output::line(&format!(
            "{} (reference: frames {:?} at 1/{} voxel, {:.1} s; scene {:.1} s)",
            scene.title,
            scene.reference_frames,
            (1.0 / o.reference_step_voxels).round(),
            scene.reference_seconds,
            scene.seconds
        ));
        output::line(&format!(
            "  {:<46} {:>9} {:>8} {:>8} {:>11} {:>8} {:>8} {:>8} {:>5}",
            "setting",
            "median ms",
            "p10 ms",
            "p90 ms",
            "Msamples/fr",
            "PSNR dB",
            "min dB",
            "max abs",
            "front"
        ));
        for r in &scene.settings {
            output::line(&format!(
                "  {:<46} {:>9.2} {:>8.2} {:>8.2} {:>11.3} {:>8.2} {:>8.2} {:>8.4} {:>5}",
                r.setting.name,
                r.ms_per_frame.median,
                r.ms_per_frame.p10,
                r.ms_per_frame.p90,
                r.samples_per_frame / 1e6,
                r.psnr_db,
                r.psnr_min_db,
                r.max_abs,
                if r.on_front { "*" } else { "" }
            ));
        }
        if let Some(d) = scene.default_result() {
            let verdict = if d.on_front {
                "on the front".to_string()
            } else {
                format!(
                    "NOT on the front (dominated by {})",
                    d.dominated_by.join("; ")
                )
            };
            let target = if scene.name.starts_with("capsid") {
                format!(
                    ", {} the {TARGET_PSNR_DB} dB target",
                    if d.psnr_db >= TARGET_PSNR_DB {
                        "meets"
                    } else {
                        "MISSES"
                    }
                )
            } else {
                String::new()
            };
            output::line(&format!(
                "  default: {:.2} dB, {:.2} ms/frame, {verdict}{target}",
                d.psnr_db, d.ms_per_frame.median
            ));
        }
        if scene.timing_noise_rel > o.ties.time_rel {
            output::line(&format!(
                "  WARNING: the default and its control differ by {:.1}% (tie: {:.1}%): \
                 timings are too noisy to rank settings that render the same pixels",
                scene.timing_noise_rel * 100.0,
                o.ties.time_rel * 100.0
            ));
        }
    }
    output::line("");
    output::line(&format!(
        "{} frames per setting after {} warm-up, settings interleaved; {} rayon threads; \
         orthographic orbit about y (1 deg steps, 20 deg elevation), one pixel per voxel; \
         front: no other setting is no slower and no less accurate and faster by > {}% or better by > {} dB",
        o.frames,
        o.warmup,
        o.threads,
        o.ties.time_rel * 100.0,
        o.ties.psnr_db
    ));
    output::line(&format!(
        "wrote {} and a chart per scene in {} ({:.0} s)",
        out.join("accuracy.json").display(),
        out.display(),
        report.seconds
    ));
}
