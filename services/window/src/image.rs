//! Image frames → planar `f32` tensors at an input's resolution.
//!
//! A prepared frame is `[3, H, W]` (R plane, G plane, B plane; rows top
//! first), values `pixel / 255`. Mono8 sources give three equal planes.
//!
//! # Resize (bit-reproducible)
//!
//! From a `sw x sh` source to `dw x dh`:
//!
//! - **Area averaging** when both `sw % dw == 0` and `sh % dh == 0` (an integer
//!   downscale factor `fx = sw/dw`, `fy = sh/dh` on both axes, 1 included, so an
//!   unchanged size is an exact `pixel / 255`): the `fx * fy` block's `u8`
//!   values are summed exactly in `u64`, then
//!   `value = (sum as f32 / (fx*fy) as f32) / 255.0`.
//!   Python: `F.avg_pool2d(x, (fy, fx)) / 255` up to float rounding.
//! - **Bilinear** otherwise, pixel centres at `+0.5` (PyTorch
//!   `interpolate(mode="bilinear", align_corners=False, antialias=False)`,
//!   OpenCV `INTER_LINEAR`): with `scale = sw as f32 / dw as f32`,
//!   `sx = max(0, (x as f32 + 0.5) * scale - 0.5)`, `x0 = min(floor(sx), sw-1)`,
//!   `x1 = min(x0 + 1, sw-1)`, `wx = sx - x0`, the same on y, and
//!   `value = ((1-wy) * ((1-wx)*p00 + wx*p01) + wy * ((1-wx)*p10 + wx*p11)) / 255.0`
//!   evaluated in `f32` in exactly that order. No antialiasing: a non-integer
//!   downscale by more than 2x aliases (choose integer factors for that).
//!
//! Everything is plain `f32` arithmetic in a fixed order (Rust never fuses
//! multiply-adds on its own), so the result is bit-identical across runs and
//! machines.

use temu_schemas::{ImageEncoding, ImageFrame};

/// Why a frame cannot become a tensor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum ImageError {
    /// JPEG decoding is not implemented yet (a later issue adds it).
    #[error("JPEG frames are not decoded yet")]
    Jpeg,
    /// A frame with no pixels.
    #[error("empty {width}x{height} frame")]
    Empty { width: u32, height: u32 },
    /// The data length does not match the size and encoding.
    #[error("{width}x{height} {encoding:?} frame needs {expected} bytes, has {found}")]
    SizeMismatch { width: u32, height: u32, encoding: ImageEncoding, expected: usize, found: usize },
}

/// Decodes and resizes `frame` to planar `[3, height, width]`, values in
/// `[0, 1]`. `width` and `height` must be at least 1 (a validated spec's are).
pub fn prepare(frame: &ImageFrame, width: u32, height: u32) -> Result<Vec<f32>, ImageError> {
    let bpp = match frame.encoding.bytes_per_pixel() {
        Some(b) => b,
        None => return Err(ImageError::Jpeg),
    };
    let (sw, sh) = (frame.width as usize, frame.height as usize);
    if sw == 0 || sh == 0 {
        return Err(ImageError::Empty { width: frame.width, height: frame.height });
    }
    let expected = frame.expected_len().unwrap_or(usize::MAX);
    if expected != frame.data.len() {
        return Err(ImageError::SizeMismatch {
            width: frame.width,
            height: frame.height,
            encoding: frame.encoding,
            expected,
            found: frame.data.len(),
        });
    }
    let (dw, dh) = (width.max(1) as usize, height.max(1) as usize);
    let mut out = vec![0.0f32; 3 * dw * dh];
    let src = Source { data: &frame.data, w: sw, bpp };
    if sw % dw == 0 && sh % dh == 0 {
        area(&src, sh, dw, dh, &mut out);
    } else {
        bilinear(&src, sh, dw, dh, &mut out);
    }
    Ok(out)
}

struct Source<'a> {
    data: &'a [u8],
    w: usize,
    bpp: usize,
}

impl Source<'_> {
    /// Channel `c` of pixel (x, y); Mono8 repeats its one channel.
    #[inline]
    fn px(&self, x: usize, y: usize, c: usize) -> u8 {
        let ch = if self.bpp == 3 { c } else { 0 };
        // In bounds: callers keep x < w, y < h and `prepare` checked the length.
        self.data.get((y * self.w + x) * self.bpp + ch).copied().unwrap_or(0)
    }
}

fn area(src: &Source<'_>, sh: usize, dw: usize, dh: usize, out: &mut [f32]) {
    let fx = src.w / dw;
    let fy = sh / dh;
    let count = (fx * fy) as f32;
    let plane = dw * dh;
    for c in 0..3 {
        for y in 0..dh {
            for x in 0..dw {
                let mut sum: u64 = 0;
                for yy in y * fy..(y + 1) * fy {
                    for xx in x * fx..(x + 1) * fx {
                        sum += u64::from(src.px(xx, yy, c));
                    }
                }
                out[c * plane + y * dw + x] = (sum as f32 / count) / 255.0;
            }
        }
    }
}

/// Source index pair and weight of each output coordinate along one axis.
fn axis(src_len: usize, dst_len: usize) -> Vec<(usize, usize, f32)> {
    let scale = src_len as f32 / dst_len as f32;
    let last = src_len - 1;
    (0..dst_len)
        .map(|i| {
            let s = ((i as f32 + 0.5) * scale - 0.5).max(0.0);
            let i0 = (s as usize).min(last);
            let i1 = (i0 + 1).min(last);
            (i0, i1, s - i0 as f32)
        })
        .collect()
}

fn bilinear(src: &Source<'_>, sh: usize, dw: usize, dh: usize, out: &mut [f32]) {
    let xs = axis(src.w, dw);
    let ys = axis(sh, dh);
    let plane = dw * dh;
    for c in 0..3 {
        for (y, &(y0, y1, wy)) in ys.iter().enumerate() {
            for (x, &(x0, x1, wx)) in xs.iter().enumerate() {
                let p00 = f32::from(src.px(x0, y0, c));
                let p01 = f32::from(src.px(x1, y0, c));
                let p10 = f32::from(src.px(x0, y1, c));
                let p11 = f32::from(src.px(x1, y1, c));
                let top = (1.0 - wx) * p00 + wx * p01;
                let bottom = (1.0 - wx) * p10 + wx * p11;
                out[c * plane + y * dw + x] = ((1.0 - wy) * top + wy * bottom) / 255.0;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use temu_schemas::Header;

    fn rgb(width: u32, height: u32, f: impl Fn(u32, u32, u32) -> u8) -> ImageFrame {
        let mut data = Vec::new();
        for y in 0..height {
            for x in 0..width {
                for c in 0..3 {
                    data.push(f(x, y, c));
                }
            }
        }
        ImageFrame { header: Header::default(), width, height, encoding: ImageEncoding::Rgb8, data }
    }

    #[test]
    fn same_size_is_exact_pixel_over_255_planar() {
        let f = rgb(3, 2, |x, y, c| (x * 50 + y * 7 + c * 3) as u8);
        let out = prepare(&f, 3, 2).unwrap();
        for c in 0..3 {
            for y in 0..2 {
                for x in 0..3 {
                    let want = (x * 50 + y * 7 + c * 3) as f32 / 255.0;
                    assert_eq!(out[(c * 2 + y) as usize * 3 + x as usize].to_bits(), want.to_bits());
                }
            }
        }
    }

    #[test]
    fn integer_downscale_averages_blocks() {
        // 4x2 -> 2x1: blocks of 2x2.
        let f = rgb(4, 2, |x, y, c| if c == 0 { (x * 10 + y * 100) as u8 } else { 255 });
        let out = prepare(&f, 2, 1).unwrap();
        // block 0: x 0,1 y 0,1 -> 0,10,100,110 -> sum 220
        assert_eq!(out[0], (220.0f32 / 4.0) / 255.0);
        // block 1: x 2,3 y 0,1 -> 20,30,120,130 -> sum 300
        assert_eq!(out[1], (300.0f32 / 4.0) / 255.0);
        assert_eq!(out[2], 1.0);
        assert_eq!(out[5], 1.0);
    }

    #[test]
    fn bilinear_upscale_matches_hand_computation() {
        // 2x1 -> 4x1: scale 0.5; sx = (x+0.5)*0.5-0.5 = -0.25, 0.25, 0.75, 1.25
        let f = rgb(2, 1, |x, _, _| if x == 0 { 0 } else { 200 });
        let out = prepare(&f, 4, 1).unwrap();
        let want = [0.0f32, 0.25 * 200.0, 0.75 * 200.0, 200.0];
        for (o, w) in out[..4].iter().zip(want) {
            assert_eq!(*o, w / 255.0, "{out:?}");
        }
    }

    #[test]
    fn mono_repeats_its_channel() {
        let f = ImageFrame {
            header: Header::default(),
            width: 2,
            height: 1,
            encoding: ImageEncoding::Mono8,
            data: vec![51, 102],
        };
        let out = prepare(&f, 2, 1).unwrap();
        assert_eq!(out, vec![0.2, 0.4, 0.2, 0.4, 0.2, 0.4]);
    }

    #[test]
    fn bad_frames_are_errors() {
        let mut f = rgb(2, 2, |_, _, _| 0);
        f.data.pop();
        assert!(matches!(prepare(&f, 2, 2), Err(ImageError::SizeMismatch { expected: 12, found: 11, .. })));
        f.encoding = ImageEncoding::Jpeg;
        assert_eq!(prepare(&f, 2, 2), Err(ImageError::Jpeg));
        let e =
            ImageFrame { header: Header::default(), width: 0, height: 5, encoding: ImageEncoding::Rgb8, data: vec![] };
        assert_eq!(prepare(&e, 2, 2), Err(ImageError::Empty { width: 0, height: 5 }));
    }

    #[test]
    fn resize_is_deterministic_and_in_range() {
        let f = rgb(17, 13, |x, y, c| ((x * 31 + y * 17 + c * 101) % 256) as u8);
        let a = prepare(&f, 5, 7).unwrap();
        let b = prepare(&f, 5, 7).unwrap();
        assert_eq!(
            a.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            b.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
        assert!(a.iter().all(|v| (0.0..=1.0).contains(v)));
    }
}
