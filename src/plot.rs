//! Charts as PNG files, drawn with `plotters` into an RGB buffer and encoded with `image`:
//! [`bar_chart`] (grouped bars: `eval`'s per-axis errors, one colour per checkpoint) and
//! [`line_chart`] (one line per series, linear or log y: loss curves, sweeps). Every chart
//! has a title, axes with tick labels, axis labels and a legend.
//!
//! Text is rendered with DejaVu Sans compiled into the binary (`assets/fonts/DejaVuSans.ttf`,
//! Bitstream Vera licence in `assets/fonts/DejaVuSans-LICENSE.txt`) through plotters'
//! `ab_glyph` backend, so no system font is needed at run time or in CI. Files are written
//! atomically (temp name, then rename).

use std::path::Path;
use std::sync::Once;

use plotters::prelude::*;

/// The font compiled into the binary.
const FONT: &[u8] = include_bytes!("../assets/fonts/DejaVuSans.ttf");
/// The family name the font is registered under.
const FAMILY: &str = "dejavu-sans";

/// Errors of chart drawing.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// The data cannot be drawn (empty, non-finite, mismatched lengths).
    #[error("{path}: {msg}")]
    Data {
        /// The chart file.
        path: String,
        /// What is wrong.
        msg: String,
    },
    /// plotters failed while drawing.
    #[error("{path}: drawing failed: {msg}")]
    Draw {
        /// The chart file.
        path: String,
        /// plotters' message.
        msg: String,
    },
    /// The PNG could not be encoded or written.
    #[error("{path}: {msg}")]
    Io {
        /// The chart file.
        path: String,
        /// The cause.
        msg: String,
    },
}

fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // the font is a compile-time constant: parsing it cannot fail at run time
        plotters::style::register_font(FAMILY, FontStyle::Normal, FONT)
            .unwrap_or_else(|_| panic!("the embedded DejaVu Sans does not parse"));
    });
}

/// Colours of the series / groups, in order (cycled past the end).
pub const PALETTE: &[RGBColor] = &[
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

fn colour(i: usize) -> RGBColor {
    PALETTE[i % PALETTE.len()]
}

/// Width and height of the charts this module writes.
pub const SIZE: (u32, u32) = (1000, 560);

/// The legend of every chart: upper right, on a translucent white box with a black border.
fn draw_legend<'a, DB, CT>(
    chart: &mut ChartContext<'a, DB, CT>,
    path: &Path,
) -> Result<(), PlotError>
where
    DB: DrawingBackend + 'a,
    CT: CoordTranslate,
{
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font((FAMILY, 15))
        .draw()
        .map_err(|e| draw_err(path, e))
}

fn draw_err(path: &Path, e: impl std::fmt::Display) -> PlotError {
    PlotError::Draw {
        path: path.display().to_string(),
        msg: e.to_string(),
    }
}

fn data_err(path: &Path, msg: impl Into<String>) -> PlotError {
    PlotError::Data {
        path: path.display().to_string(),
        msg: msg.into(),
    }
}

fn write_png(path: &Path, buf: Vec<u8>, (w, h): (u32, u32)) -> Result<(), PlotError> {
    let img = image::RgbImage::from_raw(w, h, buf).ok_or_else(|| data_err(path, "buffer size"))?;
    let mut bytes = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Png,
    )
    .map_err(|e| PlotError::Io {
        path: path.display().to_string(),
        msg: format!("encoding PNG: {e}"),
    })?;
    crate::util::atomic_write(path, &bytes).map_err(|e| PlotError::Io {
        path: path.display().to_string(),
        msg: e.to_string(),
    })
}

/// A grouped bar chart: one group of bars per category (x axis), one bar per series in each
/// group (colour = series, named in the legend), heights on a linear y axis from 0.
///
/// `values[s][c]` is series `s` at category `c` (`None`: no bar). Errors when there are no
/// categories or series, a row's length differs from `categories`, or a value is negative or
/// not finite.
pub fn bar_chart(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    categories: &[String],
    series: &[(String, Vec<Option<f64>>)],
) -> Result<(), PlotError> {
    if categories.is_empty() || series.is_empty() {
        return Err(data_err(path, "a bar chart needs categories and series"));
    }
    let mut hi = 0f64;
    for (name, v) in series {
        if v.len() != categories.len() {
            return Err(data_err(
                path,
                format!(
                    "series `{name}` has {} values for {} categories",
                    v.len(),
                    categories.len()
                ),
            ));
        }
        for x in v.iter().flatten() {
            if !x.is_finite() || *x < 0.0 {
                return Err(data_err(
                    path,
                    format!("series `{name}` has the value {x}; bars need finite values ≥ 0"),
                ));
            }
            hi = hi.max(*x);
        }
    }
    let hi = if hi > 0.0 { hi * 1.3 } else { 1.0 }; // headroom for the legend
    register_font();
    let (w, h) = SIZE;
    let mut buf = vec![0u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| draw_err(path, e))?;
        let n = categories.len();
        // group i spans x ∈ [i, i + 1); its tick and label sit at its centre i + 0.5 (drawn
        // below: plotters' own x labels of an f64 axis fall on round numbers)
        let mut chart = ChartBuilder::on(&root)
            .caption(title, (FAMILY, 24))
            .margin(16)
            .x_label_area_size(70)
            .y_label_area_size(80)
            .build_cartesian_2d(0f64..n as f64, 0f64..hi)
            .map_err(|e| draw_err(path, e))?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(0)
            .y_label_style((FAMILY, 14))
            .x_desc(x_label)
            .y_desc(y_label)
            .axis_desc_style((FAMILY, 18))
            .draw()
            .map_err(|e| draw_err(path, e))?;
        let tick_style = TextStyle::from((FAMILY, 14).into_font()).color(&BLACK).pos(
            plotters::style::text_anchor::Pos::new(
                plotters::style::text_anchor::HPos::Center,
                plotters::style::text_anchor::VPos::Top,
            ),
        );
        for (i, cat) in categories.iter().enumerate() {
            let (px, py) = chart.backend_coord(&(i as f64 + 0.5, 0.0));
            root.draw(&PathElement::new(vec![(px, py), (px, py + 6)], BLACK))
                .map_err(|e| draw_err(path, e))?;
            root.draw(&Text::new(cat.clone(), (px, py + 9), tick_style.clone()))
                .map_err(|e| draw_err(path, e))?;
        }
        let ns = series.len() as f64;
        for (si, (name, vals)) in series.iter().enumerate() {
            let c = colour(si);
            // bar s of group i covers [i + 0.1 + s·0.8/S, i + 0.1 + (s + 1)·0.8/S)
            let (a, b) = (0.1 + si as f64 * 0.8 / ns, 0.1 + (si + 1) as f64 * 0.8 / ns);
            let rects: Vec<_> = vals
                .iter()
                .enumerate()
                .filter_map(|(i, v)| {
                    v.map(|v| {
                        let x = i as f64;
                        Rectangle::new([(x + a, 0.0), (x + b, v)], c.filled())
                    })
                })
                .collect();
            chart
                .draw_series(rects)
                .map_err(|e| draw_err(path, e))?
                .label(name.as_str())
                .legend(move |(x, y)| Rectangle::new([(x, y - 6), (x + 14, y + 6)], c.filled()));
        }
        draw_legend(&mut chart, path)?;
        root.present().map_err(|e| draw_err(path, e))?;
    }
    write_png(path, buf, SIZE)
}

/// A tick label with at most 4 significant digits and no float noise (`0.30000000000000004` →
/// `0.3`, `3.0` → `3`); very small or large magnitudes in scientific notation.
pub fn tick_label(v: f64) -> String {
    if v == 0.0 {
        return "0".into();
    }
    let a = v.abs();
    if !(1e-3..1e6).contains(&a) {
        return format!("{v:.1e}");
    }
    let decimals = (3 - a.log10().floor() as i32).clamp(0, 6) as usize;
    let s = format!("{v:.decimals$}");
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    }
}

/// A line chart: one line per `(name, points)` series (colour per series, named in the
/// legend), x and y ranges from the data, `log_y` for a logarithmic y axis (every y must then
/// be > 0). Points need not be sorted; non-finite points are an error.
pub fn line_chart(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[(String, Vec<(f64, f64)>)],
    log_y: bool,
) -> Result<(), PlotError> {
    let pts = series.iter().flat_map(|(_, p)| p.iter());
    let (mut x0, mut x1, mut y0, mut y1) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for &(x, y) in pts {
        if !x.is_finite() || !y.is_finite() {
            return Err(data_err(path, format!("point ({x}, {y}) is not finite")));
        }
        if log_y && y <= 0.0 {
            return Err(data_err(
                path,
                format!("point ({x}, {y}): a log y axis needs y > 0"),
            ));
        }
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    if !x0.is_finite() {
        return Err(data_err(path, "a line chart needs at least one point"));
    }
    if x1 <= x0 {
        x1 = x0 + 1.0;
    }
    // the legend (upper right) gets the top of the plot to itself: a band of `frac` of the
    // height above the data, one legend row ≈ 5.5 % of it
    let frac = (0.055 * series.len() as f64 + 0.04).min(0.5);
    let room = frac / (1.0 - frac);
    if log_y {
        // a decade of headroom split around the data when it is flat
        if y1 <= y0 {
            (y0, y1) = (y0 / 2.0, y1 * 2.0);
        }
        (y0, y1) = (y0 / 1.1, y1 * 1.1);
        y1 *= (y1 / y0).powf(room);
    } else {
        let pad = if y1 > y0 { (y1 - y0) * 0.05 } else { 1.0 };
        (y0, y1) = (y0 - pad, y1 + pad);
        y1 += (y1 - y0) * room;
    }
    register_font();
    let (w, h) = SIZE;
    let mut buf = vec![0u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| draw_err(path, e))?;
        let mut b = ChartBuilder::on(&root);
        b.caption(title, (FAMILY, 24))
            .margin(16)
            .x_label_area_size(60)
            .y_label_area_size(90);
        macro_rules! draw {
            ($chart:expr) => {{
                let mut chart = $chart.map_err(|e| draw_err(path, e))?;
                chart
                    .configure_mesh()
                    .x_label_style((FAMILY, 14))
                    .y_label_style((FAMILY, 14))
                    .light_line_style(RGBColor(238, 238, 238))
                    .max_light_lines(3)
                    .y_label_formatter(&|y: &f64| tick_label(*y))
                    .x_label_formatter(&|x: &f64| {
                        // whole numbers (steps, epochs) without a decimal point
                        if x.fract() == 0.0 && x.abs() < 1e15 {
                            format!("{x:.0}")
                        } else {
                            format!("{x}")
                        }
                    })
                    .x_desc(x_label)
                    .y_desc(y_label)
                    .axis_desc_style((FAMILY, 18))
                    .draw()
                    .map_err(|e| draw_err(path, e))?;
                for (si, (name, p)) in series.iter().enumerate() {
                    let c = colour(si);
                    let mut p = p.clone();
                    p.sort_by(|a, b| a.0.total_cmp(&b.0));
                    chart
                        .draw_series(LineSeries::new(p, c.stroke_width(2)))
                        .map_err(|e| draw_err(path, e))?
                        .label(name.as_str())
                        .legend(move |(x, y)| {
                            PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(3))
                        });
                }
                draw_legend(&mut chart, path)?;
            }};
        }
        if log_y {
            draw!(b.build_cartesian_2d(x0..x1, (y0..y1).log_scale()));
        } else {
            draw!(b.build_cartesian_2d(x0..x1, y0..y1));
        }
        root.present().map_err(|e| draw_err(path, e))?;
    }
    write_png(path, buf, SIZE)
}

#[cfg(test)]
mod tests {
    #[test]
    fn tick_labels_have_no_float_noise() {
        assert_eq!(tick_label(0.30000000000000004), "0.3");
        assert_eq!(tick_label(0.7000000000000001), "0.7");
        assert_eq!(tick_label(3.0), "3");
        assert_eq!(tick_label(0.05), "0.05");
        assert_eq!(tick_label(1234.0), "1234");
        assert_eq!(tick_label(12.25), "12.25");
        assert_eq!(tick_label(2.5e-5), "2.5e-5");
        assert_eq!(tick_label(0.0), "0");
    }

    use super::*;

    /// The PNG decodes at [`SIZE`], is not one colour, and holds the series' colours.
    fn check_png(path: &Path, colours: &[RGBColor]) -> image::RgbImage {
        let img = image::open(path).unwrap().to_rgb8();
        assert_eq!((img.width(), img.height()), SIZE);
        let first = *img.get_pixel(0, 0);
        assert!(img.pixels().any(|p| *p != first), "blank chart");
        for c in colours {
            let n = img.pixels().filter(|p| p.0 == [c.0, c.1, c.2]).count();
            assert!(n > 50, "colour {c:?} drawn on only {n} pixels");
        }
        // text is drawn: dark pixels outside the plotted colours (title, ticks, labels)
        let dark = img.pixels().filter(|p| p.0.iter().all(|&v| v < 80)).count();
        assert!(dark > 500, "only {dark} dark pixels: no axes or text");
        img
    }

    #[test]
    fn bar_chart_is_a_png_with_a_bar_per_series_and_category() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bars.png");
        let cats: Vec<String> = ["InD", "lighting", "noise"].map(String::from).to_vec();
        bar_chart(
            &p,
            "action MSE per axis",
            "axis",
            "normalised action MSE",
            &cats,
            &[
                ("baseline".into(), vec![Some(0.5), Some(1.0), Some(2.0)]),
                ("robust".into(), vec![Some(0.4), None, Some(1.5)]),
            ],
        )
        .unwrap();
        check_png(&p, &PALETTE[..2]);
        // no stray temp file
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
        // bad data is refused, naming the series
        let e = bar_chart(&p, "t", "x", "y", &cats, &[("a".into(), vec![Some(1.0)])])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("series `a` has 1 values for 3 categories"),
            "{e}"
        );
        let e = bar_chart(
            &p,
            "t",
            "x",
            "y",
            &cats,
            &[("a".into(), vec![Some(f64::NAN); 3])],
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("NaN"), "{e}");
    }

    #[test]
    fn line_chart_is_a_png_in_linear_and_log_y() {
        let dir = tempfile::tempdir().unwrap();
        let s: Vec<(String, Vec<(f64, f64)>)> = vec![
            (
                "loss".into(),
                (0..50)
                    .map(|i| (i as f64, 2.0 / (1.0 + i as f64)))
                    .collect(),
            ),
            ("eval".into(), vec![(0.0, 1.5), (25.0, 0.3), (49.0, 0.1)]),
        ];
        for log in [false, true] {
            let p = dir.path().join(format!("lines_{log}.png"));
            line_chart(&p, "training loss", "step", "loss", &s, log).unwrap();
            check_png(&p, &PALETTE[..2]);
        }
        let p = dir.path().join("bad.png");
        let e = line_chart(&p, "t", "x", "y", &[("a".into(), vec![(0.0, 0.0)])], true)
            .unwrap_err()
            .to_string();
        assert!(e.contains("log y axis needs y > 0"), "{e}");
        let e = line_chart(&p, "t", "x", "y", &[("a".into(), vec![])], false)
            .unwrap_err()
            .to_string();
        assert!(e.contains("at least one point"), "{e}");
        assert!(!p.exists());
    }
}
