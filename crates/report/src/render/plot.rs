//! Figures as SVG strings: one or more panels on a grid, each a set of
//! lines or stems, drawn with plotters' SVG backend into memory.

use std::ops::Range;

use plotters::coord::Shift;
use plotters::coord::ranged1d::{AsRangedCoord, ValueFormatter};
use plotters::prelude::*;

use super::decimate;
use super::format::tick;

/// matplotlib's default colours, the ones the paper's figures use (blue
/// position, orange reference, green free-run prediction).
const PALETTE: [RGBColor; 10] = [
    RGBColor(0x1f, 0x77, 0xb4),
    RGBColor(0xff, 0x7f, 0x0e),
    RGBColor(0x2c, 0xa0, 0x2c),
    RGBColor(0xd6, 0x27, 0x28),
    RGBColor(0x94, 0x67, 0xbd),
    RGBColor(0x8c, 0x56, 0x4b),
    RGBColor(0xe3, 0x77, 0xc2),
    RGBColor(0x7f, 0x7f, 0x7f),
    RGBColor(0xbc, 0xbd, 0x22),
    RGBColor(0x17, 0xbe, 0xcf),
];

pub(crate) const PAPER_BLUE: RGBColor = PALETTE[0];
pub(crate) const PAPER_ORANGE: RGBColor = PALETTE[1];
pub(crate) const PAPER_GREEN: RGBColor = PALETTE[2];

/// The palette, cycling.
pub(crate) fn palette(i: usize) -> RGBColor {
    PALETTE[i % PALETTE.len()]
}

/// `#rrggbb`, for the HTML legend beside the figure.
pub(crate) fn css(color: RGBColor) -> String {
    format!("#{:02x}{:02x}{:02x}", color.0, color.1, color.2)
}

/// The points one figure may draw in all, so that the 40-optimiser,
/// 8-parameter small multiples stay a few hundred kilobytes.
const FIGURE_POINT_BUDGET: usize = 40_000;
/// However many series share a figure, each keeps at least this many.
const MIN_POINTS_PER_SERIES: usize = 64;
/// And at most this many (the brief's ceiling, above any plot's resolution).
const MAX_POINTS_PER_SERIES: usize = 2_000;
/// Round markers cost ~100 bytes each; beyond this many they are noise.
const MAX_MARKERS: usize = 400;
/// Tips on a sparse pulse train make each pulse visible; on a dense one
/// they merge into a blob.
const MAX_STEM_MARKERS: usize = 120;

pub(crate) enum Mark {
    Line {
        points: Vec<(f64, f64)>,
        color: RGBColor,
        width: u32,
        markers: bool,
    },
    /// A pulse train: a vertical segment from zero to each non-zero value.
    Stems {
        points: Vec<(f64, f64)>,
        color: RGBColor,
    },
    /// A scatter: a dot per point, filled or a ring.
    Points {
        points: Vec<(f64, f64)>,
        color: RGBColor,
        filled: bool,
    },
}

impl Mark {
    pub(crate) fn line(points: Vec<(f64, f64)>, color: RGBColor, width: u32) -> Self {
        Mark::Line {
            points,
            color,
            width,
            markers: false,
        }
    }

    fn points(&self) -> &[(f64, f64)] {
        match self {
            Mark::Line { points, .. }
            | Mark::Stems { points, .. }
            | Mark::Points { points, .. } => points,
        }
    }
}

pub(crate) struct Panel {
    pub caption: Option<String>,
    pub x_label: String,
    pub y_label: String,
    pub marks: Vec<Mark>,
    /// A logarithmic y axis when every y is positive and they span two
    /// decades or more (optimiser costs do; positions do not).
    pub log_y_when_spanning_decades: bool,
}

impl Panel {
    pub(crate) fn new(x_label: &str, y_label: &str, marks: Vec<Mark>) -> Self {
        Panel {
            caption: None,
            x_label: x_label.to_owned(),
            y_label: y_label.to_owned(),
            marks,
            log_y_when_spanning_decades: false,
        }
    }

    /// Whether any mark has a finite point to draw.
    pub(crate) fn has_data(&self) -> bool {
        self.marks
            .iter()
            .any(|m| !decimate::finite(m.points()).is_empty())
    }
}

pub(crate) struct Figure {
    pub width: u32,
    pub panel_height: u32,
    pub columns: usize,
    pub panels: Vec<Panel>,
}

/// The figure as an `<svg>` element.
pub(crate) fn draw(figure: &Figure) -> Result<String, String> {
    let columns = figure.columns.max(1);
    let rows = figure.panels.len().div_ceil(columns).max(1);
    let height = figure.panel_height * rows as u32;
    let series: usize = figure.panels.iter().map(|p| p.marks.len()).sum();
    let per_series =
        (FIGURE_POINT_BUDGET / series.max(1)).clamp(MIN_POINTS_PER_SERIES, MAX_POINTS_PER_SERIES);
    // Plotters draws on whole pixels: two points per pixel column (a low
    // and a high) show all a panel can show.
    let plot_px = (figure.width as usize / columns).saturating_sub(90).max(50);
    let cap = per_series.min(2 * plot_px);

    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (figure.width, height)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        let areas = root.split_evenly((rows, columns));
        for (panel, area) in figure.panels.iter().zip(areas.iter()) {
            draw_panel(area, panel, cap, plot_px).map_err(|e| e.to_string())?;
        }
        root.present().map_err(|e| e.to_string())?;
    }
    Ok(svg)
}

/// A mark reduced to what is drawn: line points, or stems `(x, low, high)`.
enum Drawn {
    Line {
        points: Vec<(f64, f64)>,
        color: RGBColor,
        width: u32,
        markers: bool,
    },
    Stems {
        stems: Vec<(f64, f64, f64)>,
        color: RGBColor,
    },
    Points {
        points: Vec<(f64, f64)>,
        color: RGBColor,
        filled: bool,
    },
}

fn draw_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    panel: &Panel,
    cap: usize,
    plot_px: usize,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    let finite: Vec<Vec<(f64, f64)>> = panel
        .marks
        .iter()
        .map(|m| decimate::finite(m.points()))
        .collect();
    let xs = || finite.iter().flatten().map(|p| p.0);
    let ys = || finite.iter().flatten().map(|p| p.1);
    if xs().next().is_none() {
        return Ok(());
    }
    let x_range = padded_linear(min(xs()), max(xs()), 0.0);
    let has_stems = panel.marks.iter().any(|m| matches!(m, Mark::Stems { .. }));
    let (y_lo, y_hi) = (min(ys()), max(ys()));
    let log = panel.log_y_when_spanning_decades && !has_stems && y_lo > 0.0 && y_hi / y_lo >= 100.0;

    let drawn: Vec<Drawn> = panel
        .marks
        .iter()
        .zip(&finite)
        .map(|(mark, points)| match mark {
            Mark::Line {
                color,
                width,
                markers,
                ..
            } => {
                let points = decimate::for_drawing(points, cap);
                let markers = *markers && points.len() <= MAX_MARKERS;
                Drawn::Line {
                    points,
                    color: *color,
                    width: *width,
                    markers,
                }
            }
            Mark::Stems { color, .. } => Drawn::Stems {
                stems: decimate::stems(points, plot_px, (x_range.start, x_range.end)),
                color: *color,
            },
            Mark::Points { color, filled, .. } => Drawn::Points {
                points: points.clone(),
                color: *color,
                filled: *filled,
            },
        })
        .collect();

    if log {
        let y = (y_lo / 1.25..y_hi * 1.25).log_scale();
        draw_chart(area, panel, x_range, y, &drawn)
    } else {
        let (lo, hi) = if has_stems {
            (y_lo.min(0.0), y_hi.max(0.0))
        } else {
            (y_lo, y_hi)
        };
        draw_chart(area, panel, x_range, padded_linear(lo, hi, 0.05), &drawn)
    }
}

fn draw_chart<DB: DrawingBackend, Y>(
    area: &DrawingArea<DB, Shift>,
    panel: &Panel,
    x: Range<f64>,
    y: Y,
    drawn: &[Drawn],
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>>
where
    Y: AsRangedCoord<Value = f64>,
    Y::CoordDescType: ValueFormatter<f64>,
{
    let mut builder = ChartBuilder::on(area);
    // Plotters' SVG text is its size / 1.24 in pixels: 15 gives 12 px labels.
    builder
        .margin(12)
        .x_label_area_size(46)
        .y_label_area_size(74);
    if let Some(caption) = &panel.caption {
        builder.caption(caption, ("sans-serif", 19));
    }
    let mut chart = builder.build_cartesian_2d(x, y)?;
    chart
        .configure_mesh()
        .x_desc(panel.x_label.as_str())
        .y_desc(panel.y_label.as_str())
        .x_labels(8)
        .y_labels(6)
        .x_label_formatter(&|v| tick(*v))
        .y_label_formatter(&|v| tick(*v))
        .label_style(("sans-serif", 15))
        .axis_desc_style(("sans-serif", 16))
        .bold_line_style(RGBColor(0xdd, 0xdd, 0xdd))
        .light_line_style(RGBColor(0xf2, 0xf2, 0xf2))
        .draw()?;
    for mark in drawn {
        match mark {
            Drawn::Line {
                points,
                color,
                width,
                markers,
            } => {
                chart.draw_series(LineSeries::new(
                    points.iter().copied(),
                    color.stroke_width(*width),
                ))?;
                if *markers {
                    chart.draw_series(points.iter().map(|&p| Circle::new(p, 3, color.filled())))?;
                }
            }
            Drawn::Points {
                points,
                color,
                filled,
            } => {
                let style = if *filled {
                    color.filled()
                } else {
                    color.stroke_width(2)
                };
                chart.draw_series(points.iter().map(|&p| Circle::new(p, 5, style)))?;
            }
            Drawn::Stems { stems, color } => {
                // One polyline down and up along the zero line: a fraction
                // of the bytes of one element per stem.
                let mut path = Vec::with_capacity(stems.len() * 4 + 2);
                for &(x, lo, hi) in stems {
                    path.extend([(x, 0.0), (x, hi), (x, lo), (x, 0.0)]);
                }
                chart.draw_series(LineSeries::new(path, color.stroke_width(1)))?;
                if stems.len() <= MAX_STEM_MARKERS {
                    chart.draw_series(
                        stems
                            .iter()
                            .map(|&(x, lo, hi)| (x, if hi > 0.0 { hi } else { lo }))
                            .map(|p| Circle::new(p, 2, color.filled())),
                    )?;
                }
            }
        }
    }
    Ok(())
}

fn min(values: impl Iterator<Item = f64>) -> f64 {
    values.fold(f64::INFINITY, f64::min)
}

fn max(values: impl Iterator<Item = f64>) -> f64 {
    values.fold(f64::NEG_INFINITY, f64::max)
}

/// `lo..hi` widened by `fraction` of its span on each side; a single value
/// gets a span of its own so the axis is never empty.
fn padded_linear(lo: f64, hi: f64, fraction: f64) -> Range<f64> {
    let span = hi - lo;
    if span <= f64::EPSILON * hi.abs().max(lo.abs()).max(1.0) {
        let half = if lo == 0.0 { 1.0 } else { lo.abs() * 0.05 };
        return lo - half..hi + half;
    }
    lo - span * fraction..hi + span * fraction
}

#[cfg(test)]
mod tests {
    use super::*;

    fn figure(panels: Vec<Panel>) -> Figure {
        Figure {
            width: 600,
            panel_height: 300,
            columns: 1,
            panels,
        }
    }

    #[test]
    fn a_figure_is_one_closed_svg_element() {
        let panel = Panel::new(
            "x",
            "y",
            vec![Mark::line(vec![(0.0, 1.0), (1.0, 2.0)], palette(0), 2)],
        );
        let svg = draw(&figure(vec![panel])).unwrap();
        assert!(svg.starts_with("<svg"));
        assert_eq!(svg.matches("<svg").count(), 1);
        assert!(svg.trim_end().ends_with("</svg>"));
    }

    #[test]
    fn a_single_value_and_an_empty_panel_still_draw() {
        let single = Panel::new("x", "y", vec![Mark::line(vec![(3.0, 7.0)], palette(0), 2)]);
        let empty = Panel::new("x", "y", vec![]);
        assert!(draw(&figure(vec![single, empty])).is_ok());
    }

    #[test]
    fn costs_spanning_decades_get_a_log_axis() {
        let costs: Vec<(f64, f64)> = (1..=100)
            .map(|i| (i as f64, 1e6 / (i * i) as f64))
            .collect();
        let mut panel = Panel::new("evaluation", "cost", vec![Mark::line(costs, palette(0), 2)]);
        panel.log_y_when_spanning_decades = true;
        let svg = draw(&figure(vec![panel])).unwrap();
        // A log axis labels powers of ten; a linear one over 100..1e6 would
        // label 200000, 400000, ...
        assert!(
            svg.contains(">\n1e6\n<") && svg.contains(">\n1e5\n<"),
            "no power-of-ten ticks in {svg}"
        );
    }

    #[test]
    fn stems_include_the_zero_line() {
        let panel = Panel::new(
            "iteration",
            "u",
            vec![Mark::Stems {
                points: vec![(0.0, 100.0), (1.0, 0.0), (2.0, 200.0)],
                color: palette(0),
            }],
        );
        assert!(draw(&figure(vec![panel])).is_ok());
    }
}
