//! RGB buffers to files: PNG encoding, GIF encoding with one global palette and delta frames.

use std::collections::HashMap;
use std::io::Write;
use std::path::Path;

use crate::{Error, Result};

/// Output formats the crate writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Format {
    Png,
    Svg,
    Gif,
}

/// The format of `path` by its extension (case-insensitive).
pub(crate) fn format_of(path: &Path) -> Option<Format> {
    let ext = path.extension()?.to_str()?.to_ascii_lowercase();
    match ext.as_str() {
        "png" => Some(Format::Png),
        "svg" => Some(Format::Svg),
        "gif" => Some(Format::Gif),
        _ => None,
    }
}

/// Creates the parent directory of `path` when it is missing.
pub(crate) fn ensure_parent(path: &Path) -> Result<()> {
    match path.parent() {
        Some(dir) if !dir.as_os_str().is_empty() && !dir.exists() => {
            std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))
        }
        _ => Ok(()),
    }
}

/// Checks an image size: both sides positive and the buffer small enough to allocate.
pub(crate) fn check_size(width: u32, height: u32) -> Result<()> {
    if width < 16 || height < 16 || u64::from(width) * u64::from(height) > 64 << 20 {
        return Err(Error::invalid(
            "image size",
            format!("{width}×{height} (each side at least 16, at most 64 Mpixels in all)"),
        ));
    }
    Ok(())
}

/// Writes an RGB8 buffer of `width × height` as a PNG file.
pub(crate) fn write_png(path: &Path, width: u32, height: u32, rgb: &[u8]) -> Result<()> {
    ensure_parent(path)?;
    let file = std::fs::File::create(path).map_err(|e| Error::io(path, e))?;
    let mut w = std::io::BufWriter::new(file);
    encode_png(&mut w, width, height, rgb)
        .map_err(|message| Error::Encode { path: path.to_path_buf(), message })?;
    w.flush().map_err(|e| Error::io(path, e))
}

fn encode_png(
    w: impl Write,
    width: u32,
    height: u32,
    rgb: &[u8],
) -> std::result::Result<(), String> {
    let mut enc = png::Encoder::new(w, width, height);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.set_compression(png::Compression::Best);
    let mut writer = enc.write_header().map_err(|e| e.to_string())?;
    writer.write_image_data(rgb).map_err(|e| e.to_string())?;
    writer.finish().map_err(|e| e.to_string())
}

/// Colours of the palette; index [`TRANSPARENT`] is reserved for "unchanged since the previous
/// frame".
const COLOURS: usize = 255;
const TRANSPARENT: u8 = 255;

/// Writes RGB8 frames of one size as an animated GIF looping forever, `delay_cs` hundredths of
/// a second per frame. One global palette is learnt (NeuQuant) from a sample of the frames;
/// every frame after the first stores only the rectangle that changed, with unchanged pixels
/// transparent, which keeps scrolling scenes small.
pub(crate) fn write_gif(
    path: &Path,
    width: u32,
    height: u32,
    frames: &[Vec<u8>],
    delay_cs: u16,
) -> Result<()> {
    let (w16, h16) = match (u16::try_from(width), u16::try_from(height)) {
        (Ok(w), Ok(h)) => (w, h),
        _ => return Err(Error::invalid("GIF size", format!("{width}×{height} exceeds 65535"))),
    };
    if frames.is_empty() {
        return Err(Error::invalid("frames", "no frame to write"));
    }
    let n = width as usize * height as usize;
    if let Some(i) = frames.iter().position(|f| f.len() != n * 3) {
        return Err(Error::invalid("frames", format!("frame {i} is not {width}×{height} RGB")));
    }
    let enc_err =
        |e: gif::EncodingError| Error::Encode { path: path.to_path_buf(), message: e.to_string() };

    // Palette from up to 8 frames spread over the animation.
    let picks: Vec<usize> = if frames.len() <= 8 {
        (0..frames.len()).collect()
    } else {
        (0..8).map(|k| k * (frames.len() - 1) / 7).collect()
    };
    let mut sample = Vec::with_capacity(picks.len() * n * 4);
    for &i in &picks {
        for px in frames[i].chunks_exact(3) {
            sample.extend_from_slice(&[px[0], px[1], px[2], 255]);
        }
    }
    let nq = color_quant::NeuQuant::new(10, COLOURS, &sample);
    let mut palette = nq.color_map_rgb();
    palette.resize(256 * 3, 0);
    let mut cache: HashMap<[u8; 3], u8> = HashMap::new();
    let mut index_of = |px: &[u8]| -> u8 {
        let key = [px[0], px[1], px[2]];
        *cache.entry(key).or_insert_with(|| nq.index_of(&[px[0], px[1], px[2], 255]) as u8)
    };

    ensure_parent(path)?;
    let file = std::fs::File::create(path).map_err(|e| Error::io(path, e))?;
    let mut out = std::io::BufWriter::new(file);
    {
        let mut enc = gif::Encoder::new(&mut out, w16, h16, &palette).map_err(enc_err)?;
        enc.set_repeat(gif::Repeat::Infinite).map_err(enc_err)?;
        let mut shown: Vec<u8> = Vec::new();
        let mut idx = vec![0u8; n];
        for (fi, f) in frames.iter().enumerate() {
            for (d, px) in idx.iter_mut().zip(f.chunks_exact(3)) {
                *d = index_of(px);
            }
            let mut frame = gif::Frame {
                delay: delay_cs,
                dispose: gif::DisposalMethod::Keep,
                ..gif::Frame::default()
            };
            if fi == 0 {
                frame.width = w16;
                frame.height = h16;
                frame.buffer = std::borrow::Cow::Borrowed(&idx);
                enc.write_frame(&frame).map_err(enc_err)?;
                shown.clone_from(&idx);
                continue;
            }
            // Bounding box of the changed pixels.
            let (mut x0, mut y0, mut x1, mut y1) = (usize::MAX, usize::MAX, 0usize, 0usize);
            let w = width as usize;
            for (i, (a, b)) in idx.iter().zip(&shown).enumerate() {
                if a != b {
                    let (x, y) = (i % w, i / w);
                    x0 = x0.min(x);
                    x1 = x1.max(x);
                    y0 = y0.min(y);
                    y1 = y1.max(y);
                }
            }
            if x0 == usize::MAX {
                // Nothing changed: a one-pixel transparent frame keeps the timing.
                (x0, y0, x1, y1) = (0, 0, 0, 0);
            }
            let (bw, bh) = (x1 - x0 + 1, y1 - y0 + 1);
            let mut sub = Vec::with_capacity(bw * bh);
            for y in y0..=y1 {
                for x in x0..=x1 {
                    let i = y * w + x;
                    sub.push(if idx[i] == shown[i] { TRANSPARENT } else { idx[i] });
                    shown[i] = idx[i];
                }
            }
            frame.left = x0 as u16;
            frame.top = y0 as u16;
            frame.width = bw as u16;
            frame.height = bh as u16;
            frame.transparent = Some(TRANSPARENT);
            frame.buffer = std::borrow::Cow::Owned(sub);
            enc.write_frame(&frame).map_err(enc_err)?;
        }
    }
    out.flush().map_err(|e| Error::io(path, e))
}

/// Reads a PNG file as RGB8: `(width, height, pixels)` (alpha is dropped, grey expanded).
pub fn read_png(path: &Path) -> Result<(u32, u32, Vec<u8>)> {
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let bad = |m: String| Error::Encode { path: path.to_path_buf(), message: m };
    let mut dec = png::Decoder::new(std::io::BufReader::new(file));
    dec.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut reader = dec.read_info().map_err(|e| bad(e.to_string()))?;
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).map_err(|e| bad(e.to_string()))?;
    let (w, h) = (info.width, info.height);
    let n = w as usize * h as usize;
    let channels = match info.color_type {
        png::ColorType::Grayscale => 1,
        png::ColorType::GrayscaleAlpha => 2,
        png::ColorType::Rgb => 3,
        png::ColorType::Rgba => 4,
        png::ColorType::Indexed => return Err(bad("indexed colour was not expanded".into())),
    };
    let data = &buf[..n * channels];
    let rgb = match channels {
        3 => data.to_vec(),
        4 => data.chunks_exact(4).flat_map(|p| [p[0], p[1], p[2]]).collect(),
        _ => data.chunks_exact(channels).flat_map(|p| [p[0], p[0], p[0]]).collect(),
    };
    Ok((w, h, rgb))
}

/// Reads an animated GIF and composes its frames onto the full canvas (as a viewer shows them,
/// for frames that keep what is under them): `(width, height, RGB8 frames)`.
pub fn read_gif_frames(path: &Path) -> Result<(u32, u32, Vec<Vec<u8>>)> {
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let bad = |m: String| Error::Encode { path: path.to_path_buf(), message: m };
    let mut opts = gif::DecodeOptions::new();
    opts.set_color_output(gif::ColorOutput::RGBA);
    let mut dec = opts.read_info(std::io::BufReader::new(file)).map_err(|e| bad(e.to_string()))?;
    let (w, h) = (usize::from(dec.width()), usize::from(dec.height()));
    let mut canvas = vec![0u8; w * h * 3];
    let mut frames = Vec::new();
    while let Some(f) = dec.read_next_frame().map_err(|e| bad(e.to_string()))? {
        let (fl, ft, fw) = (usize::from(f.left), usize::from(f.top), usize::from(f.width));
        for (i, px) in f.buffer.chunks_exact(4).enumerate() {
            let (x, y) = (fl + i % fw.max(1), ft + i / fw.max(1));
            if px[3] == 0 || x >= w || y >= h {
                continue;
            }
            let o = (y * w + x) * 3;
            canvas[o..o + 3].copy_from_slice(&px[..3]);
        }
        frames.push(canvas.clone());
    }
    Ok((w as u32, h as u32, frames))
}
