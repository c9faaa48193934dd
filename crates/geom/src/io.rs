//! File formats: PNG (RGB8, gray8), JPEG (read only) and `.npy` (little-endian f32 / u8, C
//! order), readable by numpy and every image tool. Readers give errors that name what is wrong.

use std::io::Cursor;

use anyhow::{anyhow, bail, Context, Result};
use npyz::WriterBuilder;
use zune_jpeg::zune_core::bytestream::ZCursor;
use zune_jpeg::zune_core::colorspace::ColorSpace;
use zune_jpeg::zune_core::options::DecoderOptions;

#[derive(Debug)]
pub struct Image {
    pub w: usize,
    pub h: usize,
    /// 1 (gray) or 3 (RGB) channels, row-major.
    pub channels: usize,
    pub data: Vec<u8>,
}

pub fn encode_png(w: usize, h: usize, channels: usize, data: &[u8]) -> Result<Vec<u8>> {
    if data.len() != w * h * channels {
        bail!(
            "image buffer has {} bytes, {w}x{h}x{channels} needs {}",
            data.len(),
            w * h * channels
        );
    }
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, w as u32, h as u32);
        enc.set_color(if channels == 3 {
            png::ColorType::Rgb
        } else {
            png::ColorType::Grayscale
        });
        enc.set_depth(png::BitDepth::Eight);
        enc.set_compression(png::Compression::Balanced);
        let mut wr = enc.write_header()?;
        wr.write_image_data(data)?;
    }
    Ok(out)
}

/// The largest image (pixels) the readers accept: 8192 × 8192.
pub const MAX_IMAGE_PIXELS: u64 = 1 << 26;

/// The longest side of a JPEG the reader accepts (within the pixel bound above).
const MAX_JPEG_SIDE: usize = 16384;

/// Decodes an 8-bit gray, gray+alpha, RGB or RGBA PNG into gray or RGB (alpha dropped).
pub fn decode_png(bytes: &[u8], what: &str) -> Result<Image> {
    let mut dec = png::Decoder::new(Cursor::new(bytes));
    dec.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut reader = dec
        .read_info()
        .map_err(|e| anyhow!("{what}: not a readable PNG: {e}"))?;
    // The header's size is only a claim: refuse absurd ones before allocating for them (found by
    // fuzzing: a 60-byte file asked for 190 GB).
    let (hw, hh) = (reader.info().width as u64, reader.info().height as u64);
    if hw * hh > MAX_IMAGE_PIXELS {
        bail!("{what}: PNG claims {hw}x{hh} pixels, more than the {MAX_IMAGE_PIXELS} allowed");
    }
    let mut buf = vec![
        0u8;
        reader
            .output_buffer_size()
            .ok_or_else(|| anyhow!("{what}: PNG too large"))?
    ];
    let info = reader
        .next_frame(&mut buf)
        .map_err(|e| anyhow!("{what}: corrupt PNG: {e}"))?;
    let (w, h) = (info.width as usize, info.height as usize);
    buf.truncate(info.buffer_size());
    let (channels, data) = match info.color_type {
        png::ColorType::Grayscale => (1, buf),
        png::ColorType::GrayscaleAlpha => (1, buf.chunks(2).map(|c| c[0]).collect()),
        png::ColorType::Rgb => (3, buf),
        png::ColorType::Rgba => (3, buf.chunks(4).flat_map(|c| [c[0], c[1], c[2]]).collect()),
        png::ColorType::Indexed => bail!("{what}: indexed PNG was not expanded"),
    };
    Ok(Image {
        w,
        h,
        channels,
        data,
    })
}

/// Decodes a PNG or a JPEG into gray or RGB, by the file's first bytes, not its name; anything
/// else is refused naming the file.
pub fn decode_image(bytes: &[u8], what: &str) -> Result<Image> {
    if bytes.starts_with(b"\x89PNG") {
        return decode_png(bytes, what);
    }
    if !bytes.starts_with(&[0xFF, 0xD8, 0xFF]) {
        bail!("{what}: neither a PNG nor a JPEG (the images may be PNG or JPEG)");
    }
    decode_jpeg(bytes, what)
}

/// Decodes a baseline or progressive JPEG (`zune-jpeg`, the decoder the `image` crate uses, with
/// its options): gray stays gray (alpha dropped), every other colour space becomes RGB.
fn decode_jpeg(bytes: &[u8], what: &str) -> Result<Image> {
    let options = DecoderOptions::default()
        .set_strict_mode(false)
        .set_max_width(MAX_JPEG_SIDE)
        .set_max_height(MAX_JPEG_SIDE);
    let mut dec = zune_jpeg::JpegDecoder::new_with_options(ZCursor::new(bytes), options);
    dec.decode_headers()
        .map_err(|e| anyhow!("{what}: corrupt JPEG: {e}"))?;
    let (w, h) = dec
        .dimensions()
        .ok_or_else(|| anyhow!("{what}: JPEG without a frame header"))?;
    if w as u64 * h as u64 > MAX_IMAGE_PIXELS {
        bail!("{what}: JPEG claims {w}x{h} pixels, more than the {MAX_IMAGE_PIXELS} allowed");
    }
    let gray = matches!(
        dec.input_colorspace(),
        Some(ColorSpace::Luma | ColorSpace::LumaA)
    );
    let (channels, out) = if gray {
        (1, ColorSpace::Luma)
    } else {
        (3, ColorSpace::RGB)
    };
    dec.set_options(dec.options().jpeg_set_out_colorspace(out));
    let data = dec
        .decode()
        .map_err(|e| anyhow!("{what}: corrupt JPEG: {e}"))?;
    if data.len() != w * h * channels {
        bail!(
            "{what}: JPEG decoded to {} bytes, {w}x{h}x{channels} needs {}",
            data.len(),
            w * h * channels
        );
    }
    Ok(Image {
        w,
        h,
        channels,
        data,
    })
}

/// Encodes a C-order `.npy` of little-endian scalars (f32 or u8 here).
fn encode_npy<T: npyz::AutoSerialize + Copy>(shape: &[usize], data: &[T]) -> Result<Vec<u8>> {
    let n: usize = shape.iter().product();
    if n != data.len() {
        bail!("npy: shape {shape:?} needs {n} values, got {}", data.len());
    }
    let mut cur = Cursor::new(Vec::new());
    {
        let shape: Vec<u64> = shape.iter().map(|&s| s as u64).collect();
        let mut w = npyz::WriteOptions::new()
            .default_dtype()
            .shape(&shape)
            .writer(&mut cur)
            .begin_nd()?;
        w.extend(data.iter().copied())?;
        w.finish()?;
    }
    Ok(cur.into_inner())
}

pub fn encode_npy_f32(shape: &[usize], data: &[f32]) -> Result<Vec<u8>> {
    encode_npy(shape, data)
}

pub fn encode_npy_u8(shape: &[usize], data: &[u8]) -> Result<Vec<u8>> {
    encode_npy(shape, data)
}

/// Checks the header is the plain dict numpy writes (one `{`, one shape tuple, no nesting)
/// before npyz parses it: its parser takes exponential time on nested brackets (found by
/// fuzzing: a 150-byte header of `{{{{` ran for minutes).
fn check_npy_header(bytes: &[u8], what: &str) -> Result<()> {
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        bail!("{what}: not a .npy file (no magic)");
    }
    let (len, start): (usize, usize) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 if bytes.len() >= 12 => (
            u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
            12,
        ),
        v => bail!("{what}: .npy version {v} is not supported"),
    };
    let header = bytes
        .get(start..start.saturating_add(len))
        .ok_or_else(|| anyhow!("{what}: .npy header runs past the end of the file"))?;
    let count = |c: u8| header.iter().filter(|&&b| b == c).count();
    if count(b'{') != 1 || count(b'}') != 1 || count(b'(') > 1 || count(b')') > 1 || count(b'[') > 0
    {
        bail!("{what}: malformed .npy header (expected a plain dict with one shape tuple)");
    }
    Ok(())
}

/// Decodes a C-order `.npy` with `ndim` axes; `what` names the file in errors.
fn decode_npy<T: npyz::Deserialize>(
    bytes: &[u8],
    what: &str,
    ndim: usize,
    kind: &str,
) -> Result<(Vec<usize>, Vec<T>)> {
    check_npy_header(bytes, what)?;
    let npy = npyz::NpyFile::new(bytes).with_context(|| format!("{what}: not a .npy file"))?;
    let shape: Vec<usize> = npy.shape().iter().map(|&s| s as usize).collect();
    if shape.len() != ndim {
        bail!("{what}: expected {ndim} axes, file has shape {shape:?}");
    }
    if npy.order() != npyz::Order::C {
        bail!("{what}: Fortran-order arrays are not supported");
    }
    // The header's shape is a claim: it must fit in the bytes that follow.
    let claimed = shape
        .iter()
        .try_fold(1u64, |a, &s| a.checked_mul(s as u64))
        .and_then(|n| n.checked_mul(std::mem::size_of::<T>().max(1) as u64));
    if claimed.is_none_or(|n| n > bytes.len() as u64) {
        bail!(
            "{what}: shape {shape:?} does not fit in a {}-byte file",
            bytes.len()
        );
    }
    let data: Vec<T> = npy
        .into_vec()
        .with_context(|| format!("{what}: expected {kind} data"))?;
    if data.len() != shape.iter().product::<usize>() {
        bail!("{what}: shape {shape:?} but {} values", data.len());
    }
    Ok((shape, data))
}

/// Reads an f32 `.npy` (C order) and checks its shape has `ndim` axes.
pub fn decode_npy_f32(bytes: &[u8], what: &str, ndim: usize) -> Result<(Vec<usize>, Vec<f32>)> {
    decode_npy(bytes, what, ndim, "little-endian f32")
}

/// Reads an f64 `.npy` (numpy's default float) and checks its shape has `ndim` axes.
pub fn decode_npy_f64(bytes: &[u8], what: &str, ndim: usize) -> Result<(Vec<usize>, Vec<f64>)> {
    decode_npy(bytes, what, ndim, "little-endian f64")
}

pub fn decode_npy_u8(bytes: &[u8], what: &str, ndim: usize) -> Result<(Vec<usize>, Vec<u8>)> {
    decode_npy(bytes, what, ndim, "u8")
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Regression (fuzzing): a PNG whose header claims 100000 × 100000 pixels is an error, not
    /// an allocation failure.
    #[test]
    fn png_with_absurd_header_size_is_an_error() {
        let mut png = encode_png(2, 2, 1, &[0, 1, 2, 3]).unwrap();
        // IHDR starts at byte 8 (length) + 4 (type); width and height follow.
        png[16..20].copy_from_slice(&100_000u32.to_be_bytes());
        png[20..24].copy_from_slice(&100_000u32.to_be_bytes());
        let err = decode_png(&png, "huge.png").unwrap_err().to_string();
        assert!(err.contains("huge.png"), "{err}");
        let crash = include_bytes!(
            "../../../fuzz/corpus/png/crash-28cabc6d4b2249445c21ba63450cbc83f64db075"
        );
        assert!(decode_png(crash, "crash.png").is_err());
    }

    /// Regression (fuzzing): nested brackets in a header are refused at once, not parsed for
    /// minutes.
    #[test]
    fn npy_with_nested_header_is_refused_quickly() {
        let crash = include_bytes!(
            "../../../fuzz/corpus/npy/timeout-b8b27c0ab3b1fab560eb873a2e45cb0b9350aeb8"
        );
        let t0 = std::time::Instant::now();
        assert!(decode_npy_u8(crash, "slow.npy", 3).is_err());
        assert!(t0.elapsed().as_secs_f64() < 1.0);
    }

    #[test]
    fn npy_whose_shape_exceeds_its_bytes_is_an_error() {
        let mut b = encode_npy_f32(&[2, 3], &[0.0; 6]).unwrap();
        b.truncate(b.len() - 4);
        let err = decode_npy_f32(&b, "short.npy", 2).unwrap_err().to_string();
        assert!(err.contains("short.npy"), "{err}");
    }

    #[test]
    fn png_and_npy_round_trip() {
        let data: Vec<u8> = (0..4 * 3 * 3).map(|i| (i * 7) as u8).collect();
        let img = decode_png(&encode_png(4, 3, 3, &data).unwrap(), "t").unwrap();
        assert_eq!((img.w, img.h, img.channels), (4, 3, 3));
        assert_eq!(img.data, data);
        let f: Vec<f32> = (0..24).map(|i| i as f32 * 0.5 - 3.0).collect();
        let (shape, back) =
            decode_npy_f32(&encode_npy_f32(&[2, 3, 4], &f).unwrap(), "t", 3).unwrap();
        assert_eq!(shape, [2, 3, 4]);
        assert_eq!(back, f);
        assert!(decode_npy_f32(b"garbage", "x.npy", 3)
            .unwrap_err()
            .to_string()
            .contains("x.npy"));
        assert!(decode_png(b"garbage", "v.png")
            .unwrap_err()
            .to_string()
            .contains("v.png"));
    }
}
