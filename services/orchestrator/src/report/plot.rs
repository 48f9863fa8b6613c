//! The evaluation's picture, drawn straight into a PNG (no plotting stack): one bar per method
//! (success rate; MILES blue, replay grey, demo-only BC orange, in the table's order), its 95%
//! Wilson interval as a black whisker, mean ground-truth progress as a dark tick. Grid lines
//! every 20 %, labelled; the task and episode count on top, each method and its successes
//! under its bar. The numbers are in evaluation.md/json.

use super::EvaluationReport;

const W: usize = 480;
const H: usize = 300;
const MARGIN: usize = 30;
/// Below the plot: two lines of labels per bar.
const BOTTOM: usize = 40;

fn fill(img: &mut [u8], x0: usize, y0: usize, x1: usize, y1: usize, c: [u8; 3]) {
    for y in y0.min(H)..y1.min(H) {
        for x in x0.min(W)..x1.min(W) {
            img[(y * W + x) * 3..(y * W + x) * 3 + 3].copy_from_slice(&c);
        }
    }
}

/// A 5 × 7 bitmap font for the labels (upper case, digits, a few signs); other characters draw
/// as a box.
const FONT: [(char, [&str; 7]); 47] = [
    (
        'A',
        [
            ".###.", "#...#", "#...#", "#####", "#...#", "#...#", "#...#",
        ],
    ),
    (
        'B',
        [
            "####.", "#...#", "#...#", "####.", "#...#", "#...#", "####.",
        ],
    ),
    (
        'C',
        [
            ".###.", "#...#", "#....", "#....", "#....", "#...#", ".###.",
        ],
    ),
    (
        'D',
        [
            "####.", "#...#", "#...#", "#...#", "#...#", "#...#", "####.",
        ],
    ),
    (
        'E',
        [
            "#####", "#....", "#....", "####.", "#....", "#....", "#####",
        ],
    ),
    (
        'F',
        [
            "#####", "#....", "#....", "####.", "#....", "#....", "#....",
        ],
    ),
    (
        'G',
        [
            ".###.", "#...#", "#....", "#.###", "#...#", "#...#", ".####",
        ],
    ),
    (
        'H',
        [
            "#...#", "#...#", "#...#", "#####", "#...#", "#...#", "#...#",
        ],
    ),
    (
        'I',
        [
            ".###.", "..#..", "..#..", "..#..", "..#..", "..#..", ".###.",
        ],
    ),
    (
        'J',
        [
            "..###", "...#.", "...#.", "...#.", "...#.", "#..#.", ".##..",
        ],
    ),
    (
        'K',
        [
            "#...#", "#..#.", "#.#..", "##...", "#.#..", "#..#.", "#...#",
        ],
    ),
    (
        'L',
        [
            "#....", "#....", "#....", "#....", "#....", "#....", "#####",
        ],
    ),
    (
        'M',
        [
            "#...#", "##.##", "#.#.#", "#.#.#", "#...#", "#...#", "#...#",
        ],
    ),
    (
        'N',
        [
            "#...#", "#...#", "##..#", "#.#.#", "#..##", "#...#", "#...#",
        ],
    ),
    (
        'O',
        [
            ".###.", "#...#", "#...#", "#...#", "#...#", "#...#", ".###.",
        ],
    ),
    (
        'P',
        [
            "####.", "#...#", "#...#", "####.", "#....", "#....", "#....",
        ],
    ),
    (
        'Q',
        [
            ".###.", "#...#", "#...#", "#...#", "#.#.#", "#..#.", ".##.#",
        ],
    ),
    (
        'R',
        [
            "####.", "#...#", "#...#", "####.", "#.#..", "#..#.", "#...#",
        ],
    ),
    (
        'S',
        [
            ".####", "#....", "#....", ".###.", "....#", "....#", "####.",
        ],
    ),
    (
        'T',
        [
            "#####", "..#..", "..#..", "..#..", "..#..", "..#..", "..#..",
        ],
    ),
    (
        'U',
        [
            "#...#", "#...#", "#...#", "#...#", "#...#", "#...#", ".###.",
        ],
    ),
    (
        'V',
        [
            "#...#", "#...#", "#...#", "#...#", "#...#", ".#.#.", "..#..",
        ],
    ),
    (
        'W',
        [
            "#...#", "#...#", "#...#", "#.#.#", "#.#.#", "#.#.#", ".#.#.",
        ],
    ),
    (
        'X',
        [
            "#...#", "#...#", ".#.#.", "..#..", ".#.#.", "#...#", "#...#",
        ],
    ),
    (
        'Y',
        [
            "#...#", "#...#", ".#.#.", "..#..", "..#..", "..#..", "..#..",
        ],
    ),
    (
        'Z',
        [
            "#####", "....#", "...#.", "..#..", ".#...", "#....", "#####",
        ],
    ),
    (
        '0',
        [
            ".###.", "#...#", "#..##", "#.#.#", "##..#", "#...#", ".###.",
        ],
    ),
    (
        '1',
        [
            "..#..", ".##..", "..#..", "..#..", "..#..", "..#..", ".###.",
        ],
    ),
    (
        '2',
        [
            ".###.", "#...#", "....#", "...#.", "..#..", ".#...", "#####",
        ],
    ),
    (
        '3',
        [
            "#####", "...#.", "..#..", "...#.", "....#", "#...#", ".###.",
        ],
    ),
    (
        '4',
        [
            "...#.", "..##.", ".#.#.", "#..#.", "#####", "...#.", "...#.",
        ],
    ),
    (
        '5',
        [
            "#####", "#....", "####.", "....#", "....#", "#...#", ".###.",
        ],
    ),
    (
        '6',
        [
            "..##.", ".#...", "#....", "####.", "#...#", "#...#", ".###.",
        ],
    ),
    (
        '7',
        [
            "#####", "....#", "...#.", "..#..", ".#...", ".#...", ".#...",
        ],
    ),
    (
        '8',
        [
            ".###.", "#...#", "#...#", ".###.", "#...#", "#...#", ".###.",
        ],
    ),
    (
        '9',
        [
            ".###.", "#...#", "#...#", ".####", "....#", "...#.", ".##..",
        ],
    ),
    (
        '%',
        [
            "##...", "##..#", "...#.", "..#..", ".#...", "#..##", "...##",
        ],
    ),
    (
        '/',
        [
            ".....", "....#", "...#.", "..#..", ".#...", "#....", ".....",
        ],
    ),
    (
        '-',
        [
            ".....", ".....", ".....", "#####", ".....", ".....", ".....",
        ],
    ),
    (
        '_',
        [
            ".....", ".....", ".....", ".....", ".....", ".....", "#####",
        ],
    ),
    (
        '.',
        [
            ".....", ".....", ".....", ".....", ".....", ".##..", ".##..",
        ],
    ),
    (
        ',',
        [
            ".....", ".....", ".....", ".....", ".##..", "..#..", ".#...",
        ],
    ),
    (
        '(',
        [
            "...#.", "..#..", ".#...", ".#...", ".#...", "..#..", "...#.",
        ],
    ),
    (
        ')',
        [
            ".#...", "..#..", "...#.", "...#.", "...#.", "..#..", ".#...",
        ],
    ),
    (
        '=',
        [
            ".....", ".....", "#####", ".....", "#####", ".....", ".....",
        ],
    ),
    (
        ':',
        [
            ".....", ".##..", ".##..", ".....", ".##..", ".##..", ".....",
        ],
    ),
    (
        ' ',
        [
            ".....", ".....", ".....", ".....", ".....", ".....", ".....",
        ],
    ),
];

fn glyph(c: char) -> [&'static str; 7] {
    let c = c.to_ascii_uppercase();
    FONT.iter().find(|(k, _)| *k == c).map_or(
        [
            "#####", "#...#", "#...#", "#...#", "#...#", "#...#", "#####",
        ],
        |(_, g)| *g,
    )
}

/// Width in pixels of `text` drawn at `scale` (6 columns per character, the last one blank).
fn text_width(text: &str, scale: usize) -> usize {
    text.chars().count() * 6 * scale
}

/// Draws `text` with its top-left corner at (x, y), each font pixel `scale` pixels wide.
fn draw_text(img: &mut [u8], x: usize, y: usize, text: &str, scale: usize, c: [u8; 3]) {
    for (i, ch) in text.chars().enumerate() {
        for (row, bits) in glyph(ch).iter().enumerate() {
            for (col, b) in bits.bytes().enumerate() {
                if b == b'#' {
                    let (px, py) = (x + (i * 6 + col) * scale, y + row * scale);
                    fill(img, px, py, px + scale, py + scale, c);
                }
            }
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
    miles::codec::encode_png(&draw(r), W as u32, H as u32)
}

/// The picture as RGB8 rows, W × H.
fn draw(r: &EvaluationReport) -> Vec<u8> {
    let mut img = vec![255u8; W * H * 3];
    let plot_h = (H - MARGIN - BOTTOM) as f64;
    let y_of = |v: f64| (H - BOTTOM) - (v.clamp(0.0, 1.0) * plot_h) as usize;
    for g in 0..=5 {
        let y = y_of(g as f64 * 0.2);
        fill(&mut img, MARGIN, y, W - MARGIN, y + 1, [215, 215, 215]);
        let label = format!("{}%", g * 20);
        let x = MARGIN.saturating_sub(text_width(&label, 1) + 2);
        draw_text(&mut img, x, y.saturating_sub(3), &label, 1, [90, 90, 90]);
    }
    let episodes = r.methods.first().map_or(0, |m| m.episodes);
    let title = format!("{}: success, {episodes} episodes", r.task);
    let scale = if text_width(&title, 2) <= W - 2 * MARGIN {
        2
    } else {
        1
    };
    draw_text(&mut img, MARGIN, 8, &title, scale, [0, 0, 0]);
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
            H - BOTTOM,
            colour(&m.method),
        );
        let xc = (x0 + x1) / 2;
        let (lo, hi) = (y_of(m.wilson95.0), y_of(m.wilson95.1));
        fill(&mut img, xc - 1, hi, xc + 2, lo + 1, [0, 0, 0]);
        fill(&mut img, xc - 8, hi, xc + 9, hi + 2, [0, 0, 0]);
        fill(&mut img, xc - 8, lo, xc + 9, lo + 2, [0, 0, 0]);
        let yp = y_of(m.mean_progress);
        fill(&mut img, x0, yp, x1, yp + 3, [40, 40, 40]);
        let centre = MARGIN + i * slot + slot / 2;
        let count = format!("{}/{}", m.successes, m.episodes);
        for (line, text) in [m.method.as_str(), count.as_str()].into_iter().enumerate() {
            let scale = if text_width(text, 2) + 8 <= slot {
                2
            } else {
                1
            };
            let fits: String = text.chars().take(slot / (6 * scale)).collect();
            let x = centre.saturating_sub(text_width(&fits, scale) / 2);
            draw_text(
                &mut img,
                x,
                H - BOTTOM + 5 + line * 17,
                &fits,
                scale,
                [0, 0, 0],
            );
        }
    }
    fill(&mut img, MARGIN, MARGIN, MARGIN + 1, H - BOTTOM, [0, 0, 0]);
    fill(
        &mut img,
        MARGIN,
        H - BOTTOM,
        W - MARGIN,
        H - BOTTOM + 1,
        [0, 0, 0],
    );
    img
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

    fn ink(img: &[u8], x0: usize, y0: usize, x1: usize, y1: usize) -> usize {
        (y0..y1)
            .flat_map(|y| (x0..x1).map(move |x| (x, y)))
            .filter(|&(x, y)| img[(y * W + x) * 3] < 100)
            .count()
    }

    #[test]
    fn the_plot_is_labelled_and_long_names_stay_inside() {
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
                method("a-method-with-a-very-long-name", 3),
            ],
            wall_s: 1.0,
        };
        let img = draw(&report);
        assert_eq!(img.len(), W * H * 3);
        // Title above the plot, tick labels left of the axis, a label under every bar.
        assert!(ink(&img, MARGIN, 0, W, MARGIN) > 100);
        assert!(ink(&img, 0, MARGIN, MARGIN - 1, H - BOTTOM) > 40);
        let slot = (W - 2 * MARGIN) / 3;
        for i in 0..3 {
            let (x0, x1) = (MARGIN + i * slot, MARGIN + (i + 1) * slot);
            assert!(ink(&img, x0, H - BOTTOM + 2, x1, H) > 20, "bar {i}");
        }
        let png = success_bars(&report);
        assert_eq!(&png[1..4], b"PNG");
        if let Ok(dir) = std::env::var("MILES_PLOT_DUMP") {
            std::fs::write(format!("{dir}/plot.png"), png).unwrap();
        }
    }
}
