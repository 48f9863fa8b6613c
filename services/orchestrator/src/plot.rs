//! The evaluation's picture, drawn straight into a PNG (no plotting stack): one bar per method
//! (success rate; MILES blue, replay grey, demo-only BC orange, in the table's order), its 95%
//! Wilson interval as a black whisker, mean ground-truth progress as a dark tick. Grid lines
//! every 20 %. The numbers are in evaluation.md/json.

use crate::stages::EvaluationReport;

const W: usize = 480;
const H: usize = 300;
const MARGIN: usize = 30;

fn fill(img: &mut [u8], x0: usize, y0: usize, x1: usize, y1: usize, c: [u8; 3]) {
    for y in y0.min(H)..y1.min(H) {
        for x in x0.min(W)..x1.min(W) {
            img[(y * W + x) * 3..(y * W + x) * 3 + 3].copy_from_slice(&c);
        }
    }
}

fn colour(method: &str) -> [u8; 3] {
    match method {
        "miles" => [31, 119, 180],
        "replay" => [150, 150, 150],
        "bc-demo" => [255, 127, 14],
        _ => [44, 160, 44],
    }
}

/// A PNG of success rates with confidence intervals.
pub fn success_bars(r: &EvaluationReport) -> Vec<u8> {
    let mut img = vec![255u8; W * H * 3];
    let plot_h = (H - 2 * MARGIN) as f64;
    let y_of = |v: f64| (H - MARGIN) - (v.clamp(0.0, 1.0) * plot_h) as usize;
    for g in 0..=5 {
        let y = y_of(g as f64 * 0.2);
        fill(&mut img, MARGIN, y, W - MARGIN, y + 1, [215, 215, 215]);
    }
    let n = r.methods.len().max(1);
    let slot = (W - 2 * MARGIN) / n;
    for (i, m) in r.methods.iter().enumerate() {
        let x0 = MARGIN + i * slot + slot / 5;
        let x1 = MARGIN + (i + 1) * slot - slot / 5;
        fill(
            &mut img,
            x0,
            y_of(m.rate),
            x1,
            H - MARGIN,
            colour(&m.method),
        );
        let xc = (x0 + x1) / 2;
        let (lo, hi) = (y_of(m.wilson95.0), y_of(m.wilson95.1));
        fill(&mut img, xc - 1, hi, xc + 2, lo + 1, [0, 0, 0]);
        fill(&mut img, xc - 8, hi, xc + 9, hi + 2, [0, 0, 0]);
        fill(&mut img, xc - 8, lo, xc + 9, lo + 2, [0, 0, 0]);
        let yp = y_of(m.mean_progress);
        fill(&mut img, x0, yp, x1, yp + 3, [40, 40, 40]);
    }
    fill(&mut img, MARGIN, MARGIN, MARGIN + 1, H - MARGIN, [0, 0, 0]);
    fill(
        &mut img,
        MARGIN,
        H - MARGIN,
        W - MARGIN,
        H - MARGIN + 1,
        [0, 0, 0],
    );
    miles::store::encode_png(&img, W as u32, H as u32)
}
