//! PNG encoding and decoding of RGB8 images, in memory (the wire's and the store's image
//! format; no files here).

/// Encodes an RGB8 buffer (`width * height * 3` bytes) as PNG.
pub fn encode_png(rgb: &[u8], width: u32, height: u32) -> Vec<u8> {
    let mut out = Vec::new();
    let mut enc = png::Encoder::new(&mut out, width, height);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.set_compression(png::Compression::Fast);
    let mut w = enc.write_header().expect("in-memory PNG header");
    w.write_image_data(rgb).expect("in-memory PNG data");
    drop(w);
    out
}

/// A depth image as a 16-bit greyscale PNG of millimetres (the usual RGB-D file format;
/// 0 = no return, 65.535 m at most).
pub fn encode_depth_png(depth: &crate::robot::DepthImage) -> Vec<u8> {
    let mut out = Vec::new();
    let mut enc = png::Encoder::new(&mut out, depth.width, depth.height);
    enc.set_color(png::ColorType::Grayscale);
    enc.set_depth(png::BitDepth::Sixteen);
    enc.set_compression(png::Compression::Fast);
    let data: Vec<u8> = depth.millimetres().flat_map(u16::to_be_bytes).collect();
    let mut w = enc.write_header().expect("in-memory PNG header");
    w.write_image_data(&data).expect("in-memory PNG data");
    drop(w);
    out
}

/// The inverse of [`encode_depth_png`].
pub fn decode_depth_png(bytes: &[u8]) -> Result<crate::robot::DepthImage, String> {
    let dec = png::Decoder::new(std::io::Cursor::new(bytes));
    let mut reader = dec.read_info().map_err(|e| format!("bad PNG: {e}"))?;
    let info = reader.info();
    if info.color_type != png::ColorType::Grayscale || info.bit_depth != png::BitDepth::Sixteen {
        return Err("a depth PNG is 16-bit greyscale".into());
    }
    let (width, height) = (info.width, info.height);
    let mut buf = vec![0; reader.output_buffer_size().ok_or("PNG too large")?];
    let frame = reader
        .next_frame(&mut buf)
        .map_err(|e| format!("bad PNG: {e}"))?;
    buf.truncate(frame.buffer_size());
    Ok(crate::robot::DepthImage::from_millimetres(
        width,
        height,
        buf.chunks_exact(2)
            .map(|b| u16::from_be_bytes([b[0], b[1]])),
    ))
}

/// Decodes a PNG to RGB8 (RGBA and grey are converted, 16-bit stripped) with its width and
/// height.
pub fn decode_png(bytes: &[u8]) -> Result<(Vec<u8>, u32, u32), String> {
    decode_png_within(bytes, u32::MAX)
}

/// [`decode_png`] for bytes from outside: an image wider or taller than `max_side` is refused
/// before its pixels are allocated.
pub fn decode_png_within(bytes: &[u8], max_side: u32) -> Result<(Vec<u8>, u32, u32), String> {
    let mut dec = png::Decoder::new(std::io::Cursor::new(bytes));
    dec.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut reader = dec.read_info().map_err(|e| format!("bad PNG: {e}"))?;
    let (w, h) = (reader.info().width, reader.info().height);
    if w > max_side || h > max_side {
        return Err(format!("{w}x{h} exceeds {max_side} per side"));
    }
    let mut buf = vec![0; reader.output_buffer_size().ok_or("PNG too large")?];
    let info = reader
        .next_frame(&mut buf)
        .map_err(|e| format!("bad PNG: {e}"))?;
    buf.truncate(info.buffer_size());
    let rgb = match info.color_type {
        png::ColorType::Rgb => buf,
        png::ColorType::Rgba => buf
            .chunks_exact(4)
            .flat_map(|p| [p[0], p[1], p[2]])
            .collect(),
        png::ColorType::Grayscale => buf.iter().flat_map(|g| [*g, *g, *g]).collect(),
        png::ColorType::GrayscaleAlpha => buf
            .chunks_exact(2)
            .flat_map(|p| [p[0], p[0], p[0]])
            .collect(),
        other => return Err(format!("unsupported PNG colour type {other:?}")),
    };
    Ok((rgb, info.width, info.height))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn png_round_trips_and_oversized_images_are_refused() {
        let rgb: Vec<u8> = (0..4 * 3 * 3).map(|i| (i * 7) as u8).collect();
        let png = encode_png(&rgb, 4, 3);
        assert_eq!(decode_png(&png).unwrap(), (rgb, 4, 3));
        let err = decode_png_within(&png, 3).unwrap_err();
        let depth = crate::robot::DepthImage {
            width: 3,
            height: 1,
            metres: vec![0.0, 0.25, 1.5],
        };
        assert_eq!(decode_depth_png(&encode_depth_png(&depth)).unwrap(), depth);
        assert!(
            decode_depth_png(&png).is_err(),
            "an RGB PNG is not a depth image"
        );
        assert!(err.contains("4x3 exceeds 3"), "{err}");
        assert!(decode_png(b"not a png").is_err());
    }
}
