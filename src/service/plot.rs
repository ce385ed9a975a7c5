//! Plots of predicted and measured flux versus θl, as SVG or PNG (plotters, with the bundled
//! DejaVu Sans so output is the same on every machine). The y axis is logarithmic: in-plane
//! reflectance spans decades between the specular peak and the wings.

use plotters::coord::Shift;
use plotters::prelude::*;
use std::sync::Once;

/// Licence: `fonts/LICENSE-DejaVu.txt` (Bitstream Vera licence, DejaVu changes public domain).
static FONT: &[u8] = include_bytes!("fonts/DejaVuSans.ttf");
/// The family name the bundled font is registered under (shared with other plot writers).
pub(crate) const FAMILY: &str = "sans-serif";

/// Registers the bundled font once per process (shared with other plot writers).
pub(crate) fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        if plotters::style::register_font(FAMILY, FontStyle::Normal, FONT).is_err() {
            tracing::error!("bundled plot font failed to load; plot labels will be missing");
        }
    });
}

/// One curve or point set, θl in degrees.
pub struct Series {
    pub label: String,
    pub theta_l_deg: Vec<f64>,
    pub values: Vec<f64>,
    /// Drawn as markers (measurements) instead of a line (predictions).
    pub points: bool,
}

pub struct PlotSpec {
    pub title: String,
    pub y_label: String,
    pub series: Vec<Series>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PlotFormat {
    Svg,
    Png,
}

const SIZE: (u32, u32) = (900, 600);

#[derive(Debug, thiserror::Error)]
#[error("plot: {0}")]
pub struct PlotError(String);

fn err<E: std::fmt::Display>(e: E) -> PlotError {
    PlotError(e.to_string())
}

fn draw<DB: DrawingBackend>(root: DrawingArea<DB, Shift>, spec: &PlotSpec) -> Result<(), PlotError>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(err)?;
    let positive = || {
        spec.series
            .iter()
            .flat_map(|s| s.values.iter().copied())
            .filter(|v| *v > 0.0 && v.is_finite())
    };
    let ymax = positive().fold(f64::MIN_POSITIVE, f64::max);
    // Show at most eight decades below the peak: the far wings are noise.
    let ymin = positive().fold(ymax, f64::min).max(ymax * 1e-8);
    let (ylo, yhi) = if ymin < ymax {
        (ymin / 1.5, ymax * 1.5)
    } else {
        (ymax / 10.0, ymax * 10.0)
    };
    let xs = || {
        spec.series
            .iter()
            .flat_map(|s| s.theta_l_deg.iter().copied())
    };
    let xmin = xs().fold(f64::INFINITY, f64::min);
    let xmax = xs().fold(f64::NEG_INFINITY, f64::max);
    let (xlo, xhi) = if xmin < xmax {
        (xmin, xmax)
    } else {
        (-90.0, 90.0)
    };
    let mut chart = ChartBuilder::on(&root)
        .caption(&spec.title, (FAMILY, 22))
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(80)
        .build_cartesian_2d(xlo..xhi, (ylo..yhi).log_scale())
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc("θl (degrees)")
        .y_desc(spec.y_label.as_str())
        .label_style((FAMILY, 14))
        .y_label_formatter(&|v| format!("{v:.1e}"))
        .draw()
        .map_err(err)?;
    let colours = [
        RGBColor(31, 119, 180),
        RGBColor(214, 39, 40),
        RGBColor(44, 160, 44),
        RGBColor(148, 103, 189),
    ];
    for (i, s) in spec.series.iter().enumerate() {
        let colour = colours[i % colours.len()];
        let data: Vec<(f64, f64)> = s
            .theta_l_deg
            .iter()
            .zip(&s.values)
            .filter(|(_, v)| **v > 0.0 && v.is_finite())
            .map(|(x, y)| (*x, *y))
            .collect();
        if s.points {
            chart
                .draw_series(data.iter().map(|&p| Circle::new(p, 3, colour.filled())))
                .map_err(err)?
                .label(s.label.as_str())
                .legend(move |(x, y)| Circle::new((x + 10, y), 3, colour.filled()));
        } else {
            chart
                .draw_series(LineSeries::new(data, colour.stroke_width(2)))
                .map_err(err)?
                .label(s.label.as_str())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2))
                });
        }
    }
    chart
        .configure_series_labels()
        .label_font((FAMILY, 14))
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(err)?;
    root.present().map_err(err)?;
    Ok(())
}

/// Renders the plot; SVG text or PNG bytes.
pub fn render(spec: &PlotSpec, format: PlotFormat) -> Result<Vec<u8>, PlotError> {
    register_font();
    match format {
        PlotFormat::Svg => {
            let mut s = String::new();
            draw(
                SVGBackend::with_string(&mut s, SIZE).into_drawing_area(),
                spec,
            )?;
            Ok(s.into_bytes())
        }
        PlotFormat::Png => {
            let mut rgb = vec![0u8; (SIZE.0 * SIZE.1 * 3) as usize];
            draw(
                BitMapBackend::with_buffer(&mut rgb, SIZE).into_drawing_area(),
                spec,
            )?;
            let mut out = Vec::new();
            let mut enc = png::Encoder::new(&mut out, SIZE.0, SIZE.1);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            let mut w = enc.write_header().map_err(err)?;
            w.write_image_data(&rgb).map_err(err)?;
            w.finish().map_err(err)?;
            Ok(out)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> PlotSpec {
        PlotSpec {
            title: "Al-1".into(),
            y_label: "flux".into(),
            series: vec![
                Series {
                    label: "predicted".into(),
                    theta_l_deg: vec![-40.0, -25.0, -10.0],
                    values: vec![1.0, 100.0, 1.0],
                    points: false,
                },
                Series {
                    label: "measured".into(),
                    theta_l_deg: vec![-40.0, -25.0],
                    values: vec![1.2, 90.0],
                    points: true,
                },
            ],
        }
    }

    #[test]
    fn svg_has_labels_and_one_marker_per_measured_point() {
        let svg = String::from_utf8(render(&spec(), PlotFormat::Svg).unwrap()).unwrap();
        assert!(svg.starts_with("<svg"));
        assert!(svg.contains("predicted") && svg.contains("measured") && svg.contains("Al-1"));
        // two data markers plus one legend marker
        assert_eq!(svg.matches("<circle").count(), 3, "{}", &svg[..200]);
    }

    #[test]
    fn png_is_a_valid_image_of_the_stated_size() {
        let bytes = render(&spec(), PlotFormat::Png).unwrap();
        let dec = png::Decoder::new(std::io::Cursor::new(bytes));
        let reader = dec.read_info().unwrap();
        assert_eq!((reader.info().width, reader.info().height), SIZE);
    }
}
