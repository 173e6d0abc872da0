//! Line and scatter charts as PNG and SVG, with an embedded font (DejaVu
//! Sans, `assets/fonts`) so charts render the same on any machine.

use std::path::Path;
use std::sync::Once;

use anyhow::{Context, Result, anyhow};
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

/// Where a chart's legend goes.
pub use plotters::prelude::SeriesLabelPosition;

static FONT: &[u8] = include_bytes!("../assets/fonts/DejaVuSans.ttf");

fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // The font is compiled in; registering it cannot fail unless the
        // file is corrupt, which the chart test would show.
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
}

/// One named series of points.
#[derive(Debug, Clone)]
pub struct Series {
    /// Legend label.
    pub name: String,
    /// Points (x, y).
    pub points: Vec<(f64, f64)>,
    /// Draw points only (no line).
    pub scatter: bool,
    /// Text drawn beside each point, in order (fewer labels than points
    /// leave the rest unlabelled).
    pub labels: Vec<String>,
    /// Marker radius in pixels; 0 picks the default (4 for scatter, 3 on
    /// lines).
    pub marker_px: u32,
    /// Draw markers as rings rather than dots, so a point drawn earlier at
    /// the same place stays visible (used to mark one point of a scatter).
    pub ring: bool,
}

impl Series {
    /// A line series.
    pub fn line(name: &str, points: Vec<(f64, f64)>) -> Series {
        Series {
            name: name.to_string(),
            points,
            scatter: false,
            labels: Vec::new(),
            marker_px: 0,
            ring: false,
        }
    }

    /// A scatter series.
    pub fn scatter(name: &str, points: Vec<(f64, f64)>) -> Series {
        Series {
            scatter: true,
            ..Series::line(name, points)
        }
    }

    /// The series with a label beside each point.
    pub fn labelled(mut self, labels: Vec<String>) -> Series {
        self.labels = labels;
        self
    }

    /// The series drawn with rings of radius `px` as markers.
    pub fn rings(mut self, px: u32) -> Series {
        self.marker_px = px;
        self.ring = true;
        self
    }

    /// Marker radius in pixels.
    fn radius(&self) -> i32 {
        match (self.marker_px, self.scatter) {
            (0, true) => 4,
            (0, false) => 3,
            (px, _) => px.min(64) as i32,
        }
    }

    /// Marker style in `colour`.
    fn marker_style(&self, colour: RGBColor) -> ShapeStyle {
        if self.ring {
            colour.stroke_width(2)
        } else {
            colour.filled()
        }
    }
}

/// A chart.
#[derive(Debug, Clone)]
pub struct Chart {
    /// Title.
    pub title: String,
    /// X axis label.
    pub x_label: String,
    /// Y axis label.
    pub y_label: String,
    /// The series.
    pub series: Vec<Series>,
    /// Logarithmic x axis.
    pub log_x: bool,
    /// Logarithmic y axis.
    pub log_y: bool,
    /// Where the legend goes (plotters' default: middle right).
    pub legend_position: SeriesLabelPosition,
}

/// The size of a chart in pixels (the PNG) and in SVG units.
const CHART_PIXELS: (u32, u32) = (900, 600);

/// Writes an 8-bit RGB buffer of `w x h` pixels as a PNG file.
fn write_rgb_png(path: &Path, w: u32, h: u32, rgb: &[u8]) -> Result<()> {
    let file =
        std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), w, h);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut writer = enc
        .write_header()
        .map_err(|e| anyhow!("writing {}: {e}", path.display()))?;
    writer
        .write_image_data(rgb)
        .map_err(|e| anyhow!("writing {}: {e}", path.display()))?;
    writer
        .finish()
        .map_err(|e| anyhow!("writing {}: {e}", path.display()))
}

const COLOURS: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

impl Chart {
    /// A chart with linear axes.
    pub fn new(title: &str, x_label: &str, y_label: &str) -> Chart {
        Chart {
            title: title.to_string(),
            x_label: x_label.to_string(),
            y_label: y_label.to_string(),
            series: Vec::new(),
            log_x: false,
            log_y: false,
            legend_position: SeriesLabelPosition::MiddleRight,
        }
    }

    /// Writes `stem.png` and `stem.svg`.
    pub fn write(&self, stem: &Path) -> Result<()> {
        register_font();
        let png = stem.with_extension("png");
        let svg = stem.with_extension("svg");
        {
            // Drawn into an RGB buffer and encoded with the png crate the
            // frames use (plotters' own encoder would pull in `image`).
            let (w, h) = CHART_PIXELS;
            let mut rgb = vec![0u8; w as usize * h as usize * 3];
            {
                let root = BitMapBackend::with_buffer(&mut rgb, (w, h)).into_drawing_area();
                self.draw(&root)
                    .with_context(|| format!("drawing {}", png.display()))?;
                root.present()
                    .map_err(|e| anyhow!("drawing {}: {e}", png.display()))?;
            }
            write_rgb_png(&png, w, h, &rgb)?;
        }
        {
            let root = SVGBackend::new(&svg, CHART_PIXELS).into_drawing_area();
            self.draw(&root)
                .with_context(|| format!("drawing {}", svg.display()))?;
            root.present()
                .map_err(|e| anyhow!("writing {}: {e}", svg.display()))?;
        }
        Ok(())
    }

    fn bounds(&self) -> ((f64, f64), (f64, f64)) {
        let pts = self.series.iter().flat_map(|s| s.points.iter().copied());
        let (mut x0, mut x1, mut y0, mut y1) = (
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        );
        for (x, y) in pts {
            if x.is_finite() && y.is_finite() {
                x0 = x0.min(x);
                x1 = x1.max(x);
                y0 = y0.min(y);
                y1 = y1.max(y);
            }
        }
        if !x0.is_finite() {
            return ((0.0, 1.0), (0.0, 1.0));
        }
        let pad = |a: f64, b: f64, log: bool| {
            if log {
                (a.max(1e-9) / 1.3, b.max(1e-9) * 1.3)
            } else {
                let d = (b - a).abs().max(1e-9) * 0.06;
                (a - d, b + d)
            }
        };
        let (mut xa, xb) = pad(x0, x1, self.log_x);
        let (mut ya, yb) = pad(y0, y1, self.log_y);
        if !self.log_x && x0 >= 0.0 {
            xa = xa.max(0.0);
        }
        if !self.log_y && y0 >= 0.0 {
            ya = ya.max(0.0);
        }
        ((xa, xb), (ya, yb))
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, plotters::coord::Shift>) -> Result<()>
    where
        DB::ErrorType: 'static,
    {
        root.fill(&WHITE).map_err(|e| anyhow!("{e}"))?;
        let ((x0, x1), (y0, y1)) = self.bounds();
        let mut builder = ChartBuilder::on(root);
        builder
            .caption(&self.title, ("sans-serif", 22))
            .margin(16)
            .x_label_area_size(48)
            .y_label_area_size(72);
        macro_rules! body {
            ($chart:expr) => {{
                let mut chart = $chart;
                chart
                    .configure_mesh()
                    .x_desc(&self.x_label)
                    .y_desc(&self.y_label)
                    .label_style(("sans-serif", 14))
                    .axis_desc_style(("sans-serif", 16))
                    .draw()
                    .map_err(|e| anyhow!("{e}"))?;
                for (i, s) in self.series.iter().enumerate() {
                    let colour = COLOURS[i % COLOURS.len()];
                    // Labels follow their points through the filter.
                    let pts: Vec<((f64, f64), Option<&str>)> = s
                        .points
                        .iter()
                        .copied()
                        .enumerate()
                        .filter(|(_, (x, y))| x.is_finite() && y.is_finite())
                        .map(|(j, p)| (p, s.labels.get(j).map(String::as_str)))
                        .collect();
                    let radius = s.radius();
                    let style = s.marker_style(colour);
                    let legend_style = style;
                    if !s.scatter {
                        let line: Vec<(f64, f64)> = pts.iter().map(|(p, _)| *p).collect();
                        chart
                            .draw_series(LineSeries::new(line, colour.stroke_width(2)))
                            .map_err(|e| anyhow!("{e}"))?
                            .label(s.name.clone())
                            .legend(move |(x, y)| {
                                PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2))
                            });
                    }
                    let markers = chart
                        .draw_series(pts.iter().map(|(p, _)| {
                            EmptyElement::at(*p) + Circle::new((0, 0), radius, style)
                        }))
                        .map_err(|e| anyhow!("{e}"))?;
                    if s.scatter {
                        markers.label(s.name.clone()).legend(move |(x, y)| {
                            Circle::new((x + 10, y), radius.min(6), legend_style)
                        });
                    }
                    // Labels of points at about one height alternate above
                    // and below them, in x order, so neighbours overlap less;
                    // in the right quarter they go left of their points, so
                    // the plot's edge does not cut them.
                    let offsets = label_offsets(&pts, y0, y1, radius);
                    let right_from = if self.log_x {
                        (x0.ln() + (x1.ln() - x0.ln()) * 0.75).exp()
                    } else {
                        x0 + (x1 - x0) * 0.75
                    };
                    chart
                        .draw_series(pts.iter().zip(offsets).filter_map(|((p, label), dy)| {
                            let label = (*label)?;
                            let font = ("sans-serif", 12).into_font().color(&BLACK);
                            let (dx, font) = if p.0 > right_from {
                                (-radius - 3, font.pos(Pos::new(HPos::Right, VPos::Top)))
                            } else {
                                (radius + 3, font)
                            };
                            Some(
                                EmptyElement::at(*p) + Text::new(label.to_string(), (dx, dy), font),
                            )
                        }))
                        .map_err(|e| anyhow!("{e}"))?;
                }
                chart
                    .configure_series_labels()
                    .position(self.legend_position.clone())
                    .background_style(WHITE.mix(0.85))
                    .border_style(BLACK)
                    .label_font(("sans-serif", 14))
                    .draw()
                    .map_err(|e| anyhow!("{e}"))?;
            }};
        }
        match (self.log_x, self.log_y) {
            (false, false) => body!(
                builder
                    .build_cartesian_2d(x0..x1, y0..y1)
                    .map_err(|e| anyhow!("{e}"))?
            ),
            (true, false) => body!(
                builder
                    .build_cartesian_2d((x0..x1).log_scale(), y0..y1)
                    .map_err(|e| anyhow!("{e}"))?
            ),
            (false, true) => body!(
                builder
                    .build_cartesian_2d(x0..x1, (y0..y1).log_scale())
                    .map_err(|e| anyhow!("{e}"))?
            ),
            (true, true) => body!(
                builder
                    .build_cartesian_2d((x0..x1).log_scale(), (y0..y1).log_scale())
                    .map_err(|e| anyhow!("{e}"))?
            ),
        }
        Ok(())
    }
}

/// Vertical pixel offsets of point labels: points within 2% of the y span
/// of each other form a row; along a row, in x order, labels take turns
/// above and below, one line further out each round.
fn label_offsets(points: &[((f64, f64), Option<&str>)], y0: f64, y1: f64, radius: i32) -> Vec<i32> {
    let near = (y1 - y0).abs() * 0.02;
    let slots = [
        -radius - 14,
        radius + 2,
        -radius - 28,
        radius + 16,
        -radius - 42,
        radius + 30,
    ];
    points
        .iter()
        .enumerate()
        .map(|(i, ((x, y), _))| {
            let rank = points
                .iter()
                .enumerate()
                .filter(|(j, ((xo, yo), _))| {
                    (yo - y).abs() <= near && (xo < x || (xo == x && *j < i))
                })
                .count();
            slots[rank % slots.len()]
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn labels_in_a_row_alternate() {
        let pts = [
            ((3.0, 10.0), None),
            ((1.0, 10.0), None),
            ((2.0, 10.05), None),
            ((2.0, 20.0), None),
            ((1.0, 10.0), None),
        ];
        // Row at 10: x order 1.0 (#1), 1.0 (#4), 2.0, 3.0; the point at 20
        // is alone.
        assert_eq!(
            label_offsets(&pts, 0.0, 20.0, 4),
            vec![20, -18, -32, -18, 6]
        );
    }

    #[test]
    fn writes_png_and_svg() {
        let dir = std::env::temp_dir().join(format!("paravol-chart-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut c = Chart::new("speedup", "nodes", "speedup");
        c.series.push(Series::line(
            "ideal",
            vec![(1.0, 1.0), (2.0, 2.0), (4.0, 4.0)],
        ));
        c.series.push(
            Series::scatter("measured", vec![(1.0, 1.0), (2.0, 1.9), (4.0, 3.5)])
                .labelled(vec!["one".into(), "two".into()]),
        );
        c.series
            .push(Series::scatter("marked", vec![(2.0, 1.9)]).rings(9));
        c.legend_position = SeriesLabelPosition::LowerRight;
        c.log_x = true;
        c.write(&dir.join("c")).unwrap();
        let png = std::fs::read(dir.join("c.png")).unwrap();
        assert_eq!(&png[1..4], b"PNG");
        // It decodes to the chart's size and holds more than the background.
        let mut reader = png::Decoder::new(std::io::Cursor::new(&png))
            .read_info()
            .unwrap();
        let mut buf = vec![0u8; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut buf).unwrap();
        assert_eq!((info.width, info.height), CHART_PIXELS);
        let first = &buf[..3];
        assert!(buf.chunks_exact(3).any(|p| p != first));
        let svg = std::fs::read_to_string(dir.join("c.svg")).unwrap();
        assert!(svg.contains("speedup") && svg.contains("<svg"));
        assert!(svg.contains("two") && svg.contains("marked"));
    }
}
