//! The evaluation's picture, drawn with plotters as PNG (its bitmap backend, DejaVu Sans
//! bundled so no system font is needed) and as SVG: one horizontal bar per method, in the
//! table's order (success rate; MILES blue, replay grey, demo-only BC orange, others green),
//! its 95% Wilson interval as a black error bar, the mean ground-truth progress as a dark
//! tick, a legend saying which is which. The numbers are in evaluation.md/json.

use plotters::coord::Shift;
use plotters::prelude::*;

use super::EvaluationReport;

const WIDTH: u32 = 760;
const INTERVAL: RGBColor = RGBColor(0, 0, 0);
const PROGRESS: RGBColor = RGBColor(40, 40, 40);

/// The chart in both formats.
pub struct Chart {
    pub png: Vec<u8>,
    pub svg: String,
}

/// Drawing failed (a backend error, as text).
#[derive(Debug, thiserror::Error)]
#[error("drawing the evaluation chart: {0}")]
pub struct PlotError(String);

/// Success rates with their confidence intervals.
pub fn success_bars(r: &EvaluationReport) -> Result<Chart, PlotError> {
    register_font();
    let size = (WIDTH, height(r.methods.len()));
    let mut rgb = vec![0u8; (size.0 * size.1 * 3) as usize];
    draw(
        &BitMapBackend::with_buffer(&mut rgb, size).into_drawing_area(),
        r,
    )?;
    let mut svg = String::new();
    draw(
        &SVGBackend::with_string(&mut svg, size).into_drawing_area(),
        r,
    )?;
    Ok(Chart {
        png: miles::codec::encode_png(&rgb, size.0, size.1),
        svg,
    })
}

/// Title, axis and legend, and a row per method (one row more holds the legend).
fn height(methods: usize) -> u32 {
    110 + 40 * (methods.max(1) as u32 + 1)
}

/// The bitmap backend draws text only with a registered font; DejaVu Sans comes with the binary.
fn register_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        plotters::style::register_font("sans-serif", FontStyle::Normal, dejavu::sans::regular())
            .unwrap_or_else(|_| panic!("the bundled DejaVu Sans is a valid font"));
    });
}

fn colour(method: &str) -> RGBColor {
    match method {
        "miles" => RGBColor(31, 119, 180),
        "replay" => RGBColor(150, 150, 150),
        "bc-demo" => RGBColor(255, 127, 14),
        _ => RGBColor(44, 160, 44),
    }
}

/// A method's row label: its name and successes.
fn label(m: &super::MethodResult) -> String {
    format!("{} {}/{}", m.method, m.successes, m.episodes)
}

fn draw<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    r: &EvaluationReport,
) -> Result<(), PlotError> {
    let err = |e: DrawingAreaErrorKind<DB::ErrorType>| PlotError(e.to_string());
    root.fill(&WHITE).map_err(err)?;
    let n = r.methods.len();
    let labels: Vec<String> = r.methods.iter().map(label).collect();
    // Method i sits on row n - 1 - i (the first on top); row -1 is the legend's.
    let row = |i: usize| (n - 1 - i) as f64;
    let label_at = |y: &f64| {
        let i = n as f64 - 1.0 - y.round();
        if (y - y.round()).abs() < 1e-6 && i >= 0.0 && (i as usize) < n {
            labels[i as usize].clone()
        } else {
            String::new()
        }
    };
    let widest = labels.iter().map(|l| l.chars().count()).max().unwrap_or(0);
    let episodes = r.methods.first().map_or(0, |m| m.episodes);
    let mut chart = ChartBuilder::on(root)
        .caption(
            format!("{}: success, {episodes} episodes per method", r.task),
            ("sans-serif", 20),
        )
        .margin(14)
        .margin_right(28)
        .x_label_area_size(48)
        .y_label_area_size(24 + 8 * widest as u32)
        .build_cartesian_2d(0f64..100f64, -1.5f64..(n as f64 - 0.5))
        .map_err(err)?;
    chart
        .configure_mesh()
        .disable_y_mesh()
        .light_line_style(WHITE)
        .x_labels(11)
        .x_label_formatter(&|v| format!("{v:.0}"))
        .x_desc("success rate (%)")
        .y_labels(2 * n + 2)
        .y_label_formatter(&label_at)
        .label_style(("sans-serif", 14))
        .draw()
        .map_err(err)?;
    chart
        .draw_series(r.methods.iter().enumerate().map(|(i, m)| {
            let y = row(i);
            Rectangle::new(
                [(0.0, y - 0.32), (100.0 * m.rate, y + 0.32)],
                colour(&m.method).filled(),
            )
        }))
        .map_err(err)?;
    let whisker = |y: f64, (lo, hi): (f64, f64)| {
        let (lo, hi) = (100.0 * lo, 100.0 * hi);
        [
            vec![(lo, y), (hi, y)],
            vec![(lo, y - 0.15), (lo, y + 0.15)],
            vec![(hi, y - 0.15), (hi, y + 0.15)],
        ]
    };
    chart
        .draw_series(r.methods.iter().enumerate().flat_map(|(i, m)| {
            whisker(row(i), m.wilson95)
                .map(|points| PathElement::new(points, INTERVAL.stroke_width(2)))
        }))
        .map_err(err)?
        .label("95% Wilson interval")
        .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], INTERVAL.stroke_width(2)));
    chart
        .draw_series(r.methods.iter().enumerate().map(|(i, m)| {
            let (x, y) = (100.0 * m.mean_progress.clamp(0.0, 1.0), row(i));
            PathElement::new([(x, y - 0.4), (x, y + 0.4)], PROGRESS.stroke_width(4))
        }))
        .map_err(err)?
        .label("mean task progress (judge)")
        .legend(|(x, y)| {
            PathElement::new([(x + 10, y - 7), (x + 10, y + 7)], PROGRESS.stroke_width(4))
        });
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .label_font(("sans-serif", 14))
        .background_style(WHITE.mix(0.9))
        .border_style(BLACK)
        .draw()
        .map_err(err)?;
    root.present().map_err(err)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::report::MethodResult;

    fn method(name: &str, successes: usize) -> MethodResult {
        let rate = successes as f64 / 10.0;
        MethodResult {
            method: name.into(),
            episodes: 10,
            successes,
            rate,
            wilson95: crate::report::wilson(successes, 10),
            mean_policy_steps: 0.0,
            mean_wall_s: 0.0,
            mean_loop_hz: 0.0,
            mean_progress: rate,
            mean_object_error_mm: 0.0,
            median_object_error_mm: 0.0,
            mean_object_error_deg: 0.0,
            median_stop_error_mm: 0.0,
            median_stop_error_deg: 0.0,
            median_aligned_error_mm: f64::NAN,
            mean_probes: 0.0,
            median_start_error_mm: f64::NAN,
            median_start_error_deg: f64::NAN,
        }
    }

    #[test]
    fn every_method_is_labelled_and_drawn_in_its_colour() {
        let report = EvaluationReport {
            task: "usb_insertion".into(),
            seeds: (10000..10010).collect(),
            variation: Default::default(),
            start: crate::config::StartMode::Anywhere,
            r: 10,
            demo_waypoints: 43,
            methods: vec![
                method("miles", 10),
                method("replay", 0),
                method("bc-demo+align+search-with-a-long-name", 3),
            ],
            wall_s: 1.0,
            robots: 1,
            over_runs: vec![],
        };
        let chart = success_bars(&report).unwrap();
        for text in [
            "usb_insertion: success, 10 episodes per method",
            "miles 10/10",
            "replay 0/10",
            "bc-demo+align+search-with-a-long-name 3/10",
            "success rate (%)",
            "95% Wilson interval",
            "mean task progress",
        ] {
            assert!(chart.svg.contains(text), "{text} missing from the SVG");
        }
        let (rgb, w, h) = miles::codec::decode_png(&chart.png).unwrap();
        assert_eq!((w, h), (WIDTH, height(3)));
        let count = |c: RGBColor| rgb.chunks(3).filter(|p| *p == [c.0, c.1, c.2]).count();
        // MILES' full bar is wider than the third method's 30%.
        let (full, third) = (count(colour("miles")), count(colour("other")));
        assert!(third > 500 && full > 2 * third, "{full} vs {third} pixels");
        if let Ok(dir) = std::env::var("MILES_PLOT_DUMP") {
            std::fs::write(format!("{dir}/evaluation.png"), &chart.png).unwrap();
            std::fs::write(format!("{dir}/evaluation.svg"), &chart.svg).unwrap();
        }
    }
}
