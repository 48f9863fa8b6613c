//! The training report's picture: loss per epoch (train blue, validation orange) on a log
//! scale, drawn with plotters as PNG (its bitmap backend, DejaVu Sans bundled so no system
//! font is needed) and as SVG. The numbers are in `report.json`.

use plotters::coord::Shift;
use plotters::prelude::*;

const SIZE: (u32, u32) = (720, 400);
const TRAIN: RGBColor = RGBColor(31, 119, 180);
const VALIDATION: RGBColor = RGBColor(255, 127, 14);

/// The loss plot in both formats.
pub struct LossPlot {
    pub png: Vec<u8>,
    pub svg: String,
}

/// Drawing failed (a backend error, as text).
#[derive(Debug, thiserror::Error)]
#[error("drawing the loss plot: {0}")]
pub struct PlotError(String);

/// Plots one loss per epoch; `validation[i]` is `None` for epochs without a validation pass.
pub fn loss_plot(train: &[f64], validation: &[Option<f64>]) -> Result<LossPlot, PlotError> {
    register_font();
    let (w, h) = SIZE;
    let mut rgb = vec![0u8; (w * h * 3) as usize];
    draw(
        &BitMapBackend::with_buffer(&mut rgb, SIZE).into_drawing_area(),
        train,
        validation,
    )?;
    let mut svg = String::new();
    draw(
        &SVGBackend::with_string(&mut svg, SIZE).into_drawing_area(),
        train,
        validation,
    )?;
    Ok(LossPlot {
        png: miles::codec::encode_png(&rgb, w, h),
        svg,
    })
}

/// The bitmap backend draws text only with a registered font; DejaVu Sans comes with the binary.
fn register_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        plotters::style::register_font("sans-serif", FontStyle::Normal, dejavu::sans::regular())
            .unwrap_or_else(|_| panic!("the bundled DejaVu Sans is a valid font"));
    });
}

/// The decades (log10) the losses span, at least one.
fn decades(train: &[f64], validation: &[Option<f64>]) -> (f64, f64) {
    let logs: Vec<f64> = positive(train.iter().copied())
        .chain(positive(validation.iter().flatten().copied()))
        .map(f64::log10)
        .collect();
    let lo = logs.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = logs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if logs.is_empty() {
        (-3.0, 0.0)
    } else {
        (lo.floor(), hi.ceil().max(lo.floor() + 1.0))
    }
}

fn positive(values: impl Iterator<Item = f64>) -> impl Iterator<Item = f64> {
    values.filter(|v| v.is_finite() && *v > 0.0)
}

fn draw<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    train: &[f64],
    validation: &[Option<f64>],
) -> Result<(), PlotError> {
    let err = |e: DrawingAreaErrorKind<DB::ErrorType>| PlotError(e.to_string());
    root.fill(&WHITE).map_err(err)?;
    let (lo, hi) = decades(train, validation);
    let epochs = train.len().max(validation.len()).max(2);
    let mut chart = ChartBuilder::on(root)
        .caption("training loss", ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(44)
        .y_label_area_size(64)
        .build_cartesian_2d(1..epochs, (10f64.powf(lo)..10f64.powf(hi)).log_scale())
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc("epoch")
        .y_desc("loss (log scale)")
        .y_label_formatter(&|v| format!("{v:.0e}"))
        .draw()
        .map_err(err)?;
    // Epoch i + 1's loss; a run of epochs without validation breaks the validation line.
    let runs = |values: Vec<Option<f64>>| {
        let mut runs: Vec<Vec<(usize, f64)>> = vec![vec![]];
        for (i, v) in values.into_iter().enumerate() {
            match v.filter(|v| v.is_finite() && *v > 0.0) {
                Some(v) => runs.last_mut().expect("one run").push((i + 1, v)),
                None => runs.push(vec![]),
            }
        }
        runs.into_iter().filter(|r| !r.is_empty())
    };
    for (name, colour, values) in [
        ("train", TRAIN, train.iter().map(|v| Some(*v)).collect()),
        ("validation", VALIDATION, validation.to_vec()),
    ] {
        let mut labelled = false;
        for run in runs(values) {
            let series = chart
                .draw_series(LineSeries::new(run, colour.stroke_width(2)))
                .map_err(err)?;
            if !labelled {
                series.label(name).legend(move |(x, y)| {
                    PathElement::new([(x, y), (x + 20, y)], colour.stroke_width(2))
                });
                labelled = true;
            }
        }
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()
        .map_err(err)?;
    root.present().map_err(err)
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_plot_has_both_curves_in_png_and_svg() {
        let plot = super::loss_plot(
            &[1.0, 0.5, 0.1, 0.05],
            &[Some(0.9), None, Some(0.2), Some(0.1)],
        )
        .unwrap();
        let (rgb, w, h) = miles::codec::decode_png(&plot.png).unwrap();
        assert_eq!((w, h), super::SIZE);
        let has = |c: [u8; 3]| rgb.chunks(3).any(|p| p == c);
        assert!(has([31, 119, 180]) && has([255, 127, 14]));
        // Labels are drawn as glyphs (dark pixels outside the plotting area's lines).
        let dark = rgb.chunks(3).filter(|p| p.iter().all(|&c| c < 80)).count();
        assert!(dark > 500, "{dark} dark pixels");
        for text in ["training loss", "epoch", "loss (log scale)", "validation"] {
            assert!(plot.svg.contains(text), "{text}");
        }
    }

    #[test]
    fn a_run_without_losses_still_draws() {
        let plot = super::loss_plot(&[], &[]).unwrap();
        assert!(plot.svg.starts_with("<svg"));
    }
}
