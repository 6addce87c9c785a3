//! Grey-level pixels of a `sensor_msgs/Image` (the encodings an OCT
//! publishes B-scans in), as 8-bit intensities, row-major.

use crate::msg::Image;

/// An image that cannot be read as grey levels.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ImageError {
    #[error("unsupported image encoding `{0}` (mono8, mono16, 32FC1)")]
    Encoding(String),
    #[error("image of {width} x {height} ({encoding}) has step {step} and {bytes} bytes, needs at least {needed}")]
    Size {
        width: usize,
        height: usize,
        encoding: String,
        step: usize,
        bytes: usize,
        needed: usize,
    },
}

impl Image {
    /// A mono8 image of `width` x `height` row-major pixels, stamped
    /// `stamp_s` (s since the epoch).
    pub fn mono8(
        seq: u32,
        stamp_s: f64,
        frame_id: &str,
        width: usize,
        height: usize,
        data: Vec<u8>,
    ) -> Image {
        Image {
            header: crate::msg::Header {
                seq,
                stamp: crate::msg::Time::from_s(stamp_s),
                frame_id: frame_id.into(),
            },
            height: height as u32,
            width: width as u32,
            encoding: "mono8".into(),
            is_bigendian: 0,
            step: width as u32,
            data,
        }
    }

    /// The pixels as 8-bit grey levels, row-major: mono8 as is, mono16
    /// shifted right by `mono16_shift` bits and clamped to 255 (8 keeps the
    /// top byte of full-range 16-bit data; 4 suits 12-bit data in 16-bit
    /// words), 32FC1 taken as 0..1.
    pub fn to_gray8(&self, mono16_shift: u32) -> Result<Vec<u8>, ImageError> {
        let (w, h) = (self.width as usize, self.height as usize);
        let bpp = match self.encoding.as_str() {
            "mono8" | "8UC1" => 1,
            "mono16" | "16UC1" => 2,
            "32FC1" => 4,
            e => return Err(ImageError::Encoding(e.to_string())),
        };
        let step = self.step as usize;
        // Widths and heights are a peer's u32s: the products saturate.
        let row_bytes = w.saturating_mul(bpp);
        if step < row_bytes || self.data.len() < step.saturating_mul(h) {
            return Err(ImageError::Size {
                width: w,
                height: h,
                encoding: self.encoding.clone(),
                step,
                bytes: self.data.len(),
                needed: row_bytes.saturating_mul(h),
            });
        }
        if w == 0 {
            // No pixels, however many (empty) rows are declared.
            return Ok(Vec::new());
        }
        let mut px = vec![0u8; w * h];
        for r in 0..h {
            let row = &self.data[r * step..r * step + w * bpp];
            let out = &mut px[r * w..(r + 1) * w];
            match bpp {
                1 => out.copy_from_slice(row),
                2 => {
                    for (o, c) in out.iter_mut().zip(row.chunks_exact(2)) {
                        let v = if self.is_bigendian != 0 {
                            u16::from_be_bytes([c[0], c[1]])
                        } else {
                            u16::from_le_bytes([c[0], c[1]])
                        };
                        *o = (v >> mono16_shift.min(15)).min(255) as u8;
                    }
                }
                _ => {
                    for (o, c) in out.iter_mut().zip(row.chunks_exact(4)) {
                        let b = [c[0], c[1], c[2], c[3]];
                        let v = if self.is_bigendian != 0 {
                            f32::from_be_bytes(b)
                        } else {
                            f32::from_le_bytes(b)
                        };
                        // 32FC1 intensities are taken as 0..1 (non-finite -> 0).
                        *o = if v.is_finite() {
                            (v.clamp(0.0, 1.0) * 255.0).round() as u8
                        } else {
                            0
                        };
                    }
                }
            }
        }
        Ok(px)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msg::Header;

    fn img(enc: &str, bpp: usize, px: &[u8]) -> Image {
        Image {
            header: Header::default(),
            height: 1,
            width: (px.len() / bpp) as u32,
            encoding: enc.into(),
            is_bigendian: 0,
            step: px.len() as u32,
            data: px.to_vec(),
        }
    }

    fn to_gray8(img: &Image) -> Result<Vec<u8>, ImageError> {
        img.to_gray8(8)
    }

    #[test]
    fn encodings_become_8_bit_b_scans() {
        let b = to_gray8(&img("mono8", 1, &[0, 7, 255])).unwrap();
        assert_eq!((b[0], b[1], b[2]), (0, 7, 255));
        // mono16 little-endian: 0x1234 -> top byte 0x12; 12-bit 0x0fff -> 255 with shift 4.
        let m16 = img("mono16", 2, &[0x34, 0x12, 0xff, 0x0f]);
        let b = to_gray8(&m16).unwrap();
        assert_eq!((b[0], b[1]), (0x12, 0x0f));
        let b = m16.to_gray8(4).unwrap();
        assert_eq!((b[0], b[1]), (255, 255));
        let mut f = Vec::new();
        for v in [0.0f32, 0.5, 2.0, f32::NAN] {
            f.extend_from_slice(&v.to_le_bytes());
        }
        let b = to_gray8(&img("32FC1", 4, &f)).unwrap();
        assert_eq!((b[0], b[1], b[2], b[3]), (0, 128, 255, 0));
        let e = to_gray8(&img("rgb8", 3, &[1, 2, 3]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("unsupported image encoding `rgb8`"), "{e}");
        let mut short = img("mono8", 1, &[1, 2, 3]);
        short.data.truncate(2);
        assert!(to_gray8(&short)
            .unwrap_err()
            .to_string()
            .contains("needs at least 3"));
    }

    /// 32FC1 of 2^31 x 2^31 overflowed the size in the error (found by
    /// fuzzing); a zero-width image of 2^32 - 1 rows looped over every
    /// empty row (found beside it).
    #[test]
    fn hostile_sizes_are_errors_or_empty_quickly() {
        let mut huge = img("32FC1", 4, &[0; 8]);
        (huge.width, huge.height, huge.step) = (1 << 31, 1 << 31, u32::MAX);
        assert!(matches!(to_gray8(&huge), Err(ImageError::Size { .. })));
        let mut empty = img("mono8", 1, &[]);
        (empty.width, empty.height, empty.step) = (0, u32::MAX, 0);
        let t = std::time::Instant::now();
        assert_eq!(to_gray8(&empty).unwrap(), Vec::<u8>::new());
        assert!(t.elapsed() < std::time::Duration::from_millis(100));
    }
}
