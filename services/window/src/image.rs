//! Image frames → planar `u8` frames at an input's resolution.
//!
//! A prepared frame is `[3, H, W]` (R plane, G plane, B plane; rows top
//! first) of `u8` pixels, rounded to nearest after the resize; the model reads
//! `pixel / 255` ([`temu_schemas::window::WindowInput::values`]). Mono8
//! sources give three equal planes.
//!
//! # JPEG
//!
//! A `jpeg` frame is decoded with the `image` crate (its `zune-jpeg`
//! decoder, full resolution, no DCT scaling), grayscale JPEGs as Mono8 and
//! everything else as rgb8, then resized exactly as a raw frame of the
//! decoded pixels would be — so a JPEG frame and the rgb8 frame `image`
//! decodes from it give bit-identical tensors. The frame's declared
//! `width`/`height` must be the JPEG's own ([`ImageError::JpegSize`]
//! otherwise); a stream that does not decode is [`ImageError::JpegInvalid`].
//! Each frame is decoded and resized once, when it is pushed: the
//! [`crate::Assembler`] keeps prepared frames, shared by every window that
//! overlaps them, and evicts them with the rest of the stream's samples (so
//! the per-stream cache is bounded by the window span, or `history_ns` for
//! tactile).
//!
//! # Resize (bit-reproducible)
//!
//! From a `sw x sh` source to `dw x dh`:
//!
//! - **Area averaging** when both `sw % dw == 0` and `sh % dh == 0` (an integer
//!   downscale factor `fx = sw/dw`, `fy = sh/dh` on both axes, 1 included, so an
//!   unchanged size keeps every pixel): the `fx * fy` block's `u8` values are
//!   summed exactly in `u64`, then `pixel = (sum + n/2) / n` in integers
//!   (`n = fx*fy`: the mean rounded half up). Python:
//!   `torch.floor(F.avg_pool2d(x.double(), (fy, fx)) + 0.5)` (exact: the block
//!   sums are integers, so the double mean rounds the same).
//! - **Bilinear** otherwise, pixel centres at `+0.5` (PyTorch
//!   `interpolate(mode="bilinear", align_corners=False, antialias=False)`,
//!   OpenCV `INTER_LINEAR`): with `scale = sw as f32 / dw as f32`,
//!   `sx = max(0, (x as f32 + 0.5) * scale - 0.5)`, `x0 = min(floor(sx), sw-1)`,
//!   `x1 = min(x0 + 1, sw-1)`, `wx = sx - x0`, the same on y, and
//!   `v = (1-wy) * ((1-wx)*p00 + wx*p01) + wy * ((1-wx)*p10 + wx*p11)`
//!   evaluated in `f32` in exactly that order, then
//!   `pixel = floor(v + 0.5)` clamped to `0..=255`. No antialiasing: a
//!   non-integer downscale by more than 2x aliases (choose integer factors for
//!   that).
//!
//! Rounding to `u8` loses at most half a grey level (`0.5/255`) against the
//! `f32` resize this crate made before window encoding version 2, and nothing
//! for an unchanged size (the simulator's 32×32 default and the shipped
//! models' inputs): their windows are bit-identical to the `f32` ones.
//!
//! Everything is plain `f32` arithmetic in a fixed order (Rust never fuses
//! multiply-adds on its own), so the result is bit-identical across runs and
//! machines.

use temu_schemas::{ImageEncoding, ImageFrame, Message};

/// Why a frame cannot become a tensor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum ImageError {
    /// The JPEG stream does not decode (corrupt, truncated, not a JPEG, or
    /// over the wire format's size limits).
    #[error("the JPEG frame does not decode")]
    JpegInvalid,
    /// The JPEG decodes to another size than the frame declares.
    #[error("the frame declares {width}x{height}, its JPEG is {decoded_width}x{decoded_height}")]
    JpegSize { width: u32, height: u32, decoded_width: u32, decoded_height: u32 },
    /// A frame with no pixels.
    #[error("empty {width}x{height} frame")]
    Empty { width: u32, height: u32 },
    /// The data length does not match the size and encoding.
    #[error("{width}x{height} {encoding:?} frame needs {expected} bytes, has {found}")]
    SizeMismatch { width: u32, height: u32, encoding: ImageEncoding, expected: usize, found: usize },
}

/// Decodes and resizes `frame` to planar `[3, height, width]` `u8` pixels.
/// `width` and `height` must be at least 1 (a validated spec's are).
pub fn prepare(frame: &ImageFrame, width: u32, height: u32) -> Result<Vec<u8>, ImageError> {
    let (sw, sh) = (frame.width as usize, frame.height as usize);
    if sw == 0 || sh == 0 {
        return Err(ImageError::Empty { width: frame.width, height: frame.height });
    }
    let decoded;
    let (pixels, bpp): (&[u8], usize) = match frame.encoding.bytes_per_pixel() {
        Some(bpp) => {
            check_raw_len(frame)?;
            (&frame.data, bpp)
        }
        None => {
            let (px, bpp) = decode_jpeg(&frame.data, frame.width, frame.height)?;
            decoded = px;
            (&decoded, bpp)
        }
    };
    let (dw, dh) = (width.max(1) as usize, height.max(1) as usize);
    let mut out = vec![0u8; 3 * dw * dh];
    let src = Source { data: pixels, w: sw, bpp };
    if (sw, sh) == (dw, dh) {
        planar(&src, dw * dh, &mut out);
    } else if sw % dw == 0 && sh % dh == 0 {
        area(&src, sh, dw, dh, &mut out);
    } else {
        bilinear(&src, sh, dw, dh, &mut out);
    }
    Ok(out)
}

/// A raw frame's data must be exactly its size times its bytes per pixel.
fn check_raw_len(frame: &ImageFrame) -> Result<(), ImageError> {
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
    Ok(())
}

/// Decodes a JPEG frame that declares `width` x `height`: its pixels (Mono8
/// for a grayscale JPEG, else rgb8) and bytes per pixel.
pub fn decode_jpeg(data: &[u8], width: u32, height: u32) -> Result<(Vec<u8>, usize), ImageError> {
    let mut reader = ::image::ImageReader::with_format(std::io::Cursor::new(data), ::image::ImageFormat::Jpeg);
    let mut limits = ::image::Limits::default();
    limits.max_image_width = Some(temu_schemas::wire::MAX_IMAGE_DIM);
    limits.max_image_height = Some(temu_schemas::wire::MAX_IMAGE_DIM);
    limits.max_alloc = Some(temu_schemas::wire::MAX_IMAGE_BYTES as u64 * 2);
    reader.limits(limits);
    let img = reader.decode().map_err(|_| ImageError::JpegInvalid)?;
    if (img.width(), img.height()) != (width, height) {
        return Err(ImageError::JpegSize { width, height, decoded_width: img.width(), decoded_height: img.height() });
    }
    Ok(match img {
        ::image::DynamicImage::ImageLuma8(g) => (g.into_raw(), 1),
        other => (other.to_rgb8().into_raw(), 3),
    })
}

/// A raw frame (rgb8 or mono8) as a baseline JPEG at `quality` (1..=100),
/// with the same header and size; a JPEG frame is returned unchanged. The
/// `jpeg-encoder` crate, scalar (its optional AVX2 path is not enabled, so
/// no code path is picked by the CPU at run time; 124
/// against 68 frames/s of 640×480 for the `image` crate's encoder in
/// `temu bench --quick` here). What
/// `temu ingest --jpeg-quality` and the PoseIt importer's `--downscale`
/// publish. Errors: an empty frame, a wrong data length, quality 0.
pub fn encode_jpeg(frame: &ImageFrame, quality: u8) -> Result<ImageFrame, ImageError> {
    let color = match frame.encoding {
        ImageEncoding::Jpeg => return Ok(frame.clone()),
        ImageEncoding::Rgb8 => jpeg_encoder::ColorType::Rgb,
        ImageEncoding::Mono8 => jpeg_encoder::ColorType::Luma,
    };
    if frame.width == 0 || frame.height == 0 {
        return Err(ImageError::Empty { width: frame.width, height: frame.height });
    }
    check_raw_len(frame)?;
    let (Ok(w), Ok(h)) = (u16::try_from(frame.width), u16::try_from(frame.height)) else {
        return Err(ImageError::JpegInvalid);
    };
    if !(1..=100).contains(&quality) {
        return Err(ImageError::JpegInvalid);
    }
    let mut out = Vec::with_capacity(frame.data.len() / 8);
    jpeg_encoder::Encoder::new(&mut out, quality).encode(&frame.data, w, h, color).map_err(|_| ImageError::JpegInvalid)?;
    Ok(ImageFrame { header: frame.header, width: frame.width, height: frame.height, encoding: ImageEncoding::Jpeg, data: out })
}

/// Replaces the raw image frame of `msg` by its JPEG at `quality` (other
/// messages, and a frame that cannot be encoded — empty, wrong length — are
/// left as they are, for the windowing core to count): what `temu ingest
/// --jpeg-quality` and `temu sim --jpeg-quality` do to every message.
pub fn encode_message(msg: &mut Message, quality: u8) {
    if let Message::Tactile(f) | Message::Rgb(f) | Message::SideCam(f) | Message::TopCam(f) = msg {
        if let Ok(j) = encode_jpeg(f, quality) {
            *f = j;
        }
    }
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

/// The same size: interleaved pixels to planar, nothing else (what the
/// simulator's default frames take).
fn planar(src: &Source<'_>, plane: usize, out: &mut [u8]) {
    let (r, rest) = out.split_at_mut(plane);
    let (g, b) = rest.split_at_mut(plane);
    // Zipped iterators: no index, so no bounds check in the loop.
    if src.bpp == 3 {
        for ((px, r), (g, b)) in src.data.chunks_exact(3).zip(r.iter_mut()).zip(g.iter_mut().zip(b.iter_mut())) {
            *r = px[0];
            *g = px[1];
            *b = px[2];
        }
    } else {
        for ((&v, r), (g, b)) in src.data.iter().zip(r.iter_mut()).zip(g.iter_mut().zip(b.iter_mut())) {
            *r = v;
            *g = v;
            *b = v;
        }
    }
}

/// Integer downscale: each output pixel the mean of its `fx × fy` block,
/// rounded half up. Rows are summed into per-output-column accumulators in
/// one pass over the source (no per-pixel index arithmetic).
fn area(src: &Source<'_>, sh: usize, dw: usize, dh: usize, out: &mut [u8]) {
    let fx = src.w / dw;
    let fy = sh / dh;
    let count = (fx * fy) as u32;
    let plane = dw * dh;
    let row_len = src.w * src.bpp;
    // Sums of one output row, [x][c]; at most 4096² × 255 < 2³² per block.
    let mut sums = vec![[0u32; 3]; dw];
    for y in 0..dh {
        sums.iter_mut().for_each(|s| *s = [0; 3]);
        for yy in y * fy..(y + 1) * fy {
            let row = src.data.get(yy * row_len..(yy + 1) * row_len).unwrap_or(&[]);
            for (x, s) in sums.iter_mut().enumerate() {
                let block = row.get(x * fx * src.bpp..(x + 1) * fx * src.bpp).unwrap_or(&[]);
                if src.bpp == 3 {
                    for px in block.chunks_exact(3) {
                        s[0] += u32::from(px[0]);
                        s[1] += u32::from(px[1]);
                        s[2] += u32::from(px[2]);
                    }
                } else {
                    let v: u32 = block.iter().map(|&v| u32::from(v)).sum();
                    s[0] += v;
                    s[1] += v;
                    s[2] += v;
                }
            }
        }
        for (x, s) in sums.iter().enumerate() {
            for c in 0..3 {
                // The mean of u8 values, rounded half up: at most 255.
                out[c * plane + y * dw + x] = u8::try_from((s[c] + count / 2) / count).unwrap_or(u8::MAX);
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

fn bilinear(src: &Source<'_>, sh: usize, dw: usize, dh: usize, out: &mut [u8]) {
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
                let v = (1.0 - wy) * top + wy * bottom;
                // A convex combination of u8 values: in [0, 255] up to rounding; `as` saturates.
                out[c * plane + y * dw + x] = (v + 0.5).floor().clamp(0.0, 255.0) as u8;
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

    /// The per-pixel definitions the fast paths must equal: block means rounded half up, same-size copy.
    fn area_by_definition(f: &ImageFrame, dw: usize, dh: usize) -> Vec<u8> {
        let bpp = if f.encoding == ImageEncoding::Mono8 { 1 } else { 3 };
        let (w, h) = (f.width as usize, f.height as usize);
        let (fx, fy) = (w / dw, h / dh);
        let mut out = vec![0u8; 3 * dw * dh];
        for c in 0..3 {
            for y in 0..dh {
                for x in 0..dw {
                    let mut sum = 0u64;
                    for yy in y * fy..(y + 1) * fy {
                        for xx in x * fx..(x + 1) * fx {
                            sum += u64::from(f.data[(yy * w + xx) * bpp + if bpp == 3 { c } else { 0 }]);
                        }
                    }
                    let n = (fx * fy) as u64;
                    out[(c * dh + y) * dw + x] = ((sum + n / 2) / n) as u8;
                }
            }
        }
        out
    }

    #[test]
    fn fast_paths_equal_the_per_pixel_definition() {
        let mut seed = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed >> 24) as u8
        };
        for (w, h, dw, dh) in [(32, 32, 32, 32), (7, 5, 7, 5), (640, 480, 32, 32), (640, 480, 16, 16), (64, 48, 32, 24), (9, 6, 3, 2), (5, 5, 1, 1)] {
            let data: Vec<u8> = (0..w * h * 3).map(|_| next()).collect();
            let f = ImageFrame { header: Header::default(), width: w, height: h, encoding: ImageEncoding::Rgb8, data };
            assert_eq!(prepare(&f, dw, dh).unwrap(), area_by_definition(&f, dw as usize, dh as usize), "rgb8 {w}x{h} -> {dw}x{dh}");
            let mono = ImageFrame { encoding: ImageEncoding::Mono8, data: f.data[..(w * h) as usize].to_vec(), ..f };
            assert_eq!(prepare(&mono, dw, dh).unwrap(), area_by_definition(&mono, dw as usize, dh as usize), "mono8 {w}x{h} -> {dw}x{dh}");
        }
    }

    #[test]
    fn same_size_keeps_every_pixel_planar() {
        let f = rgb(3, 2, |x, y, c| (x * 50 + y * 7 + c * 3) as u8);
        let out = prepare(&f, 3, 2).unwrap();
        for c in 0..3 {
            for y in 0..2 {
                for x in 0..3 {
                    assert_eq!(out[(c * 2 + y) as usize * 3 + x as usize], (x * 50 + y * 7 + c * 3) as u8);
                }
            }
        }
    }

    #[test]
    fn integer_downscale_averages_blocks() {
        // 4x2 -> 2x1: blocks of 2x2.
        let f = rgb(4, 2, |x, y, c| if c == 0 { (x * 10 + y * 100) as u8 } else { 255 });
        let out = prepare(&f, 2, 1).unwrap();
        // block 0: x 0,1 y 0,1 -> 0,10,100,110 -> sum 220 -> 55
        assert_eq!(out[0], 55);
        // block 1: x 2,3 y 0,1 -> 20,30,120,130 -> sum 300 -> 75
        assert_eq!(out[1], 75);
        assert_eq!(out[2], 255);
        assert_eq!(out[5], 255);
        // Halves round up: (1 + 2) / 2 = 1.5 -> 2; (1 + 1 + 1 + 2) / 4 = 1.25 -> 1.
        let g = rgb(2, 1, |x, _, _| 1 + x as u8);
        assert_eq!(prepare(&g, 1, 1).unwrap(), vec![2, 2, 2]);
        let h = rgb(2, 2, |x, y, _| if x == 1 && y == 1 { 2 } else { 1 });
        assert_eq!(prepare(&h, 1, 1).unwrap(), vec![1, 1, 1]);
    }

    #[test]
    fn bilinear_upscale_matches_hand_computation() {
        // 2x1 -> 4x1: scale 0.5; sx = (x+0.5)*0.5-0.5 = -0.25, 0.25, 0.75, 1.25
        let f = rgb(2, 1, |x, _, _| if x == 0 { 0 } else { 200 });
        let out = prepare(&f, 4, 1).unwrap();
        assert_eq!(out[..4], [0, 50, 150, 200], "{out:?}");
        // 2x1 -> 3x1: scale 2/3; sx = 0, 0.5, 1.1667 -> 0, 100 (half up), 200.
        let three = prepare(&f, 3, 1).unwrap();
        assert_eq!(three[..3], [0, 100, 200], "{three:?}");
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
        assert_eq!(out, vec![51, 102, 51, 102, 51, 102]);
    }

    #[test]
    fn bad_frames_are_errors() {
        let mut f = rgb(2, 2, |_, _, _| 0);
        f.data.pop();
        assert!(matches!(prepare(&f, 2, 2), Err(ImageError::SizeMismatch { expected: 12, found: 11, .. })));
        f.encoding = ImageEncoding::Jpeg;
        assert_eq!(prepare(&f, 2, 2), Err(ImageError::JpegInvalid));
        let e =
            ImageFrame { header: Header::default(), width: 0, height: 5, encoding: ImageEncoding::Rgb8, data: vec![] };
        assert_eq!(prepare(&e, 2, 2), Err(ImageError::Empty { width: 0, height: 5 }));
    }

    #[test]
    fn a_jpeg_frame_gives_the_tensor_of_the_pixels_image_decodes_from_it() {
        let raw = rgb(40, 30, |x, y, c| ((x * 7 + y * 13 + c * 60) % 256) as u8);
        let jpeg = encode_jpeg(&raw, 90).unwrap();
        assert_eq!(jpeg.encoding, ImageEncoding::Jpeg);
        assert!(jpeg.data.starts_with(&[0xFF, 0xD8]) && jpeg.data.len() < raw.data.len());
        // What the `image` crate decodes, as a raw frame, through the same resize.
        let decoded = ::image::load_from_memory_with_format(&jpeg.data, ::image::ImageFormat::Jpeg).unwrap().to_rgb8();
        let as_raw = ImageFrame { data: decoded.into_raw(), ..raw.clone() };
        for (w, h) in [(40, 30), (20, 15), (8, 6), (13, 11)] {
            assert_eq!(prepare(&jpeg, w, h).unwrap(), prepare(&as_raw, w, h).unwrap(), "{w}x{h}");
        }
        // Close to the original pixels at quality 90 (a smooth gradient).
        let (a, b) = (prepare(&jpeg, 40, 30).unwrap(), prepare(&raw, 40, 30).unwrap());
        let mean = a.iter().zip(&b).map(|(&x, &y)| f32::from(x.abs_diff(y))).sum::<f32>() / a.len() as f32 / 255.0;
        assert!(mean < 0.05, "{mean}");
        // Grayscale JPEGs decode as Mono8: three equal planes.
        let mono = ImageFrame { encoding: ImageEncoding::Mono8, data: vec![128; 16 * 8], width: 16, height: 8, header: Header::default() };
        let out = prepare(&encode_jpeg(&mono, 95).unwrap(), 16, 8).unwrap();
        assert_eq!(out[..128], out[128..256]);
        assert_eq!(out[..128], out[256..]);
    }

    #[test]
    fn corrupt_or_mis_sized_jpegs_are_errors() {
        let raw = rgb(16, 16, |x, y, _| (x * 16 + y) as u8);
        let jpeg = encode_jpeg(&raw, 80).unwrap();
        let mut truncated = jpeg.clone();
        truncated.data.truncate(jpeg.data.len() / 2);
        assert_eq!(prepare(&truncated, 8, 8), Err(ImageError::JpegInvalid));
        let mut garbage = jpeg.clone();
        garbage.data = vec![0xFF, 0xD8, 0xFF, 0xE0, 1, 2, 3];
        assert_eq!(prepare(&garbage, 8, 8), Err(ImageError::JpegInvalid));
        let mut wrong = jpeg.clone();
        wrong.width = 32;
        assert_eq!(
            prepare(&wrong, 8, 8),
            Err(ImageError::JpegSize { width: 32, height: 16, decoded_width: 16, decoded_height: 16 })
        );
        assert_eq!(encode_jpeg(&raw, 0), Err(ImageError::JpegInvalid));
    }

    #[test]
    fn resize_is_deterministic_and_in_range() {
        let f = rgb(17, 13, |x, y, c| ((x * 31 + y * 17 + c * 101) % 256) as u8);
        let a = prepare(&f, 5, 7).unwrap();
        let b = prepare(&f, 5, 7).unwrap();
        assert_eq!(a, b);
    }
}
