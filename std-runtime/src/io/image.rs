//! Reading and writing colour (PNG/JPEG, RGB8) and depth (PNG, u16) images;
//! errors name the file.

use crate::error::{Error, Result};
use image::{ImageBuffer, ImageEncoder, Luma};
use std::path::Path;

/// A decoded colour image: `(width, height, RGB8 row-major)`.
pub type Rgb8 = (u32, u32, Vec<u8>);

/// Reads a colour image (any PNG/JPEG colour type is converted to RGB8).
pub fn read_rgb(path: &Path) -> Result<Rgb8> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let img = image::load_from_memory(&bytes).map_err(|e| Error::image(path, e.to_string()))?;
    let img = img.to_rgb8();
    Ok((img.width(), img.height(), img.into_raw()))
}

/// Reads a 16-bit single-channel depth PNG as raw `u16` values.
pub fn read_depth_u16(path: &Path) -> Result<(u32, u32, Vec<u16>)> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let img = image::load_from_memory(&bytes).map_err(|e| Error::image(path, e.to_string()))?;
    match img {
        image::DynamicImage::ImageLuma16(b) => Ok((b.width(), b.height(), b.into_raw())),
        other => Err(Error::image(
            path,
            format!(
                "depth must be a 16-bit grayscale PNG, found {:?}",
                other.color()
            ),
        )),
    }
}

/// Depth in metres from raw values: `raw / scale`, with `0` and the values in
/// `invalid` mapped to 0 (invalid).
#[must_use]
pub fn depth_to_metres(raw: &[u16], scale: f32, invalid: &[u16]) -> Vec<f32> {
    raw.iter()
        .map(|&r| {
            if r == 0 || invalid.contains(&r) {
                0.0
            } else {
                r as f32 / scale
            }
        })
        .collect()
}

/// PNG bytes of an RGB8 image.
pub fn encode_png_rgb(w: u32, h: u32, rgb: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new(&mut out)
        .write_image(rgb, w, h, image::ExtendedColorType::Rgb8)
        .expect("in-memory PNG encoding");
    out
}

/// JPEG bytes of an RGB8 image at `quality` (1-100).
pub fn encode_jpeg(w: u32, h: u32, rgb: &[u8], quality: u8) -> Vec<u8> {
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, quality)
        .write_image(rgb, w, h, image::ExtendedColorType::Rgb8)
        .expect("in-memory JPEG encoding");
    out
}

/// 16-bit PNG bytes of depth in metres: `round(d * scale)`, 0 for invalid or
/// out-of-range depth.
pub fn encode_depth_png(w: u32, h: u32, depth: &[f32], scale: f32) -> Vec<u8> {
    let raw: Vec<u16> = depth
        .iter()
        .map(|&d| {
            let v = (d * scale).round();
            if d.is_finite() && d > 0.0 && v < 65535.0 {
                v as u16
            } else {
                0
            }
        })
        .collect();
    let img: ImageBuffer<Luma<u16>, Vec<u16>> =
        ImageBuffer::from_raw(w, h, raw).expect("depth buffer size");
    // The PNG encoder takes native-endian u16 bytes for L16.
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new(&mut out)
        .write_image(
            bytemuck::cast_slice(img.as_raw()),
            w,
            h,
            image::ExtendedColorType::L16,
        )
        .expect("in-memory PNG encoding");
    out
}
