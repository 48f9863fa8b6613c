//! The training report's picture: loss curves (train blue, validation orange) on a log scale,
//! drawn straight into a PNG so the trainer needs no plotting stack. Numbers are in
//! `report.json`; horizontal grid lines mark each decade.

const W: usize = 640;
const H: usize = 360;
const MARGIN: usize = 30;

fn put(img: &mut [u8], x: usize, y: usize, c: [u8; 3]) {
    if x < W && y < H {
        img[(y * W + x) * 3..(y * W + x) * 3 + 3].copy_from_slice(&c);
    }
}

fn line(img: &mut [u8], (x0, y0): (f64, f64), (x1, y1): (f64, f64), c: [u8; 3]) {
    let n = ((x1 - x0).abs().max((y1 - y0).abs()) as usize).max(1);
    for i in 0..=n {
        let t = i as f64 / n as f64;
        let (x, y) = (x0 + (x1 - x0) * t, y0 + (y1 - y0) * t);
        for (dx, dy) in [(0, 0), (1, 0), (0, 1)] {
            put(img, x as usize + dx, y as usize + dy, c);
        }
    }
}

/// A PNG of the loss curves.
pub fn loss_plot(train: &[f64], validation: &[Option<f64>]) -> Vec<u8> {
    let mut img = vec![255u8; W * H * 3];
    let all: Vec<f64> = train
        .iter()
        .copied()
        .chain(validation.iter().flatten().copied())
        .filter(|v| v.is_finite() && *v > 0.0)
        .collect();
    let (lo, hi) = all
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v.log10()), b.max(v.log10()))
        });
    let (lo, hi) = if all.is_empty() {
        (-3.0, 0.0)
    } else {
        (lo.floor(), hi.ceil().max(lo.floor() + 1.0))
    };
    let n = train.len().max(2);
    let px = |i: usize| MARGIN as f64 + i as f64 * (W - 2 * MARGIN) as f64 / (n - 1) as f64;
    let py = |v: f64| {
        let f = (v.log10() - lo) / (hi - lo);
        (H - MARGIN) as f64 - f * (H - 2 * MARGIN) as f64
    };
    let grey = [210, 210, 210];
    for d in lo as i32..=hi as i32 {
        let y = py(10f64.powi(d));
        line(&mut img, (MARGIN as f64, y), ((W - MARGIN) as f64, y), grey);
    }
    let black = [0, 0, 0];
    line(
        &mut img,
        (MARGIN as f64, MARGIN as f64),
        (MARGIN as f64, (H - MARGIN) as f64),
        black,
    );
    line(
        &mut img,
        (MARGIN as f64, (H - MARGIN) as f64),
        ((W - MARGIN) as f64, (H - MARGIN) as f64),
        black,
    );
    let mut curve = |values: Vec<Option<f64>>, c: [u8; 3]| {
        let mut prev: Option<(f64, f64)> = None;
        for (i, v) in values.into_iter().enumerate() {
            match v.filter(|v| v.is_finite() && *v > 0.0) {
                Some(v) => {
                    let p = (px(i), py(v));
                    if let Some(q) = prev {
                        line(&mut img, q, p, c);
                    } else {
                        line(&mut img, p, p, c);
                    }
                    prev = Some(p);
                }
                None => prev = None,
            }
        }
    };
    curve(train.iter().map(|v| Some(*v)).collect(), [31, 119, 180]);
    curve(validation.to_vec(), [255, 127, 14]);
    miles::codec::encode_png(&img, W as u32, H as u32)
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_plot_is_a_png_with_both_curves() {
        let png = super::loss_plot(
            &[1.0, 0.5, 0.1, 0.05],
            &[Some(0.9), None, Some(0.2), Some(0.1)],
        );
        let (rgb, w, h) = miles::codec::decode_png(&png).unwrap();
        assert_eq!((w, h), (640, 360));
        let has = |c: [u8; 3]| rgb.chunks(3).any(|p| p == c);
        assert!(has([31, 119, 180]) && has([255, 127, 14]));
    }
}
