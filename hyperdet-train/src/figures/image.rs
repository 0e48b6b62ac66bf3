//! PNG encoding and decoding: [`Image`], the RGBA8 image every figure is drawn into, and
//! [`decode_png`].

use super::*;

/// An RGBA8 image, not premultiplied, row-major, `width * height * 4` bytes.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Image {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Pixel bytes, RGBA, row-major.
    pub rgba: Vec<u8>,
}

impl Image {
    /// Encodes the image as an 8-bit RGBA PNG.
    pub fn encode_png(&self) -> Result<Vec<u8>> {
        let expected = self.width as usize * self.height as usize * 4;
        if self.width == 0 || self.height == 0 || self.rgba.len() != expected {
            bail!(
                "invalid image: {}x{} with {} bytes",
                self.width,
                self.height,
                self.rgba.len()
            );
        }
        let mut out = Vec::new();
        let mut enc = png::Encoder::new(&mut out, self.width, self.height);
        enc.set_color(png::ColorType::Rgba);
        enc.set_depth(png::BitDepth::Eight);
        let mut writer = enc.write_header().context("png header")?;
        writer.write_image_data(&self.rgba).context("png data")?;
        writer.finish().context("png finish")?;
        Ok(out)
    }

    /// The RGBA value at `(x, y)`; `[0, 0, 0, 0]` outside the image.
    pub fn pixel(&self, x: u32, y: u32) -> [u8; 4] {
        if x >= self.width || y >= self.height {
            return [0; 4];
        }
        let i = (y as usize * self.width as usize + x as usize) * 4;
        match self.rgba.get(i..i + 4) {
            Some(p) => [p[0], p[1], p[2], p[3]],
            None => [0; 4],
        }
    }
}

/// Decodes PNG bytes (any bit depth / colour type the `png` crate reads,
/// expanded to 8 bits) into an RGBA8 [`Image`].
pub fn decode_png(bytes: &[u8]) -> Result<Image> {
    let mut dec = png::Decoder::new(std::io::Cursor::new(bytes));
    dec.set_transformations(png::Transformations::normalize_to_color8());
    let mut reader = dec.read_info().context("png header")?;
    let size = reader.output_buffer_size().context("png too large")?;
    let mut buf = vec![0u8; size];
    let info = reader.next_frame(&mut buf).context("png data")?;
    buf.truncate(info.buffer_size());
    let (w, h) = (info.width as usize, info.height as usize);
    let channels = match info.color_type {
        png::ColorType::Rgba => 4,
        png::ColorType::Rgb => 3,
        png::ColorType::GrayscaleAlpha => 2,
        png::ColorType::Grayscale => 1,
        png::ColorType::Indexed => bail!("unexpanded palette image"),
    };
    if info.bit_depth != png::BitDepth::Eight || info.line_size < w * channels {
        bail!("unsupported png layout");
    }
    let mut rgba = Vec::with_capacity(w * h * 4);
    for row in buf.chunks(info.line_size).take(h) {
        for p in row[..w * channels].chunks_exact(channels) {
            rgba.extend_from_slice(&match channels {
                4 => [p[0], p[1], p[2], p[3]],
                3 => [p[0], p[1], p[2], 255],
                2 => [p[0], p[0], p[0], p[1]],
                _ => [p[0], p[0], p[0], 255],
            });
        }
    }
    if rgba.len() != w * h * 4 {
        bail!("truncated png data");
    }
    Ok(Image {
        width: info.width,
        height: info.height,
        rgba,
    })
}
