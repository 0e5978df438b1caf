//! Camera frames as the autonomy receives them: 8-bit RGB, row-major from the top-left.

/// Image errors.
#[derive(Debug, thiserror::Error)]
pub enum ImageError {
    #[error("PNG encoding: {0}")]
    Png(#[from] png::EncodingError),
}

/// An RGB image, row-major from the top-left, 3 bytes per pixel.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Image {
    pub width: u32,
    pub height: u32,
    #[serde(with = "serde_bytes")]
    pub rgb: Vec<u8>,
}

impl Image {
    /// A black image.
    pub fn new(width: u32, height: u32) -> Self {
        Self {
            width,
            height,
            rgb: vec![0; width as usize * height as usize * 3],
        }
    }

    /// Pixel at column `x`, row `y`.
    pub fn pixel(&self, x: u32, y: u32) -> [u8; 3] {
        let i = (y as usize * self.width as usize + x as usize) * 3;
        [self.rgb[i], self.rgb[i + 1], self.rgb[i + 2]]
    }

    /// Sets the pixel at column `x`, row `y` (ignored outside the image).
    pub fn set_pixel(&mut self, x: u32, y: u32, c: [u8; 3]) {
        if x < self.width && y < self.height {
            let i = (y as usize * self.width as usize + x as usize) * 3;
            self.rgb[i..i + 3].copy_from_slice(&c);
        }
    }

    /// The image scaled up by an integer factor (nearest neighbour), for viewing.
    pub fn upscaled(&self, k: u32) -> Image {
        let k = k.max(1);
        let mut out = Image::new(self.width * k, self.height * k);
        for y in 0..out.height {
            for x in 0..out.width {
                out.set_pixel(x, y, self.pixel(x / k, y / k));
            }
        }
        out
    }

    /// PNG encoding (8-bit RGB) in memory.
    pub fn encode_png(&self) -> Result<Vec<u8>, ImageError> {
        let mut buf = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut buf, self.width, self.height);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            let mut w = enc.write_header()?;
            w.write_image_data(&self.rgb)?;
            w.finish()?;
        }
        Ok(buf)
    }

    /// Decodes an 8-bit RGB or RGBA PNG (alpha dropped), e.g. a commanded goal image.
    /// Sides above 1024 pixels are refused (the protocol's limit).
    pub fn decode_png(bytes: &[u8]) -> Result<Image, String> {
        let dec = png::Decoder::new(std::io::Cursor::new(bytes));
        let mut reader = dec
            .read_info()
            .map_err(|e| format!("not a PNG image: {e}"))?;
        let (w, h, color, depth) = {
            let i = reader.info();
            (i.width, i.height, i.color_type, i.bit_depth)
        };
        if w == 0 || h == 0 || w > 1024 || h > 1024 {
            return Err(format!("PNG is {w}x{h}; sides must be 1..=1024"));
        }
        if depth != png::BitDepth::Eight {
            return Err(format!("PNG bit depth {depth:?}; 8-bit expected"));
        }
        let channels = match color {
            png::ColorType::Rgb => 3,
            png::ColorType::Rgba => 4,
            c => return Err(format!("PNG colour type {c:?}; RGB or RGBA expected")),
        };
        let size = w as usize * h as usize * channels;
        let mut buf = vec![0u8; reader.output_buffer_size().unwrap_or(size).max(size)];
        let info = reader
            .next_frame(&mut buf)
            .map_err(|e| format!("PNG does not decode: {e}"))?;
        let data = buf
            .get(..info.buffer_size())
            .filter(|d| d.len() == size)
            .ok_or_else(|| format!("PNG {w}x{h} decoded to {} bytes", info.buffer_size()))?;
        let rgb = if channels == 3 {
            data.to_vec()
        } else {
            data.chunks_exact(4)
                .flat_map(|c| [c[0], c[1], c[2]])
                .collect()
        };
        Ok(Image {
            width: w,
            height: h,
            rgb,
        })
    }
}
