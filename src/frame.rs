//! Frames as they leave a camera: which camera, which trigger, when, and the
//! pixels (encoded or raw). The same type comes from MCAP replay and from the
//! live iceoryx2 transport.

/// Pixel layout of a raw image.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum PixelFormat {
    /// 8-bit R, G, B.
    Rgb8 = 0,
    /// 8-bit B, G, R.
    Bgr8 = 1,
    /// 8-bit grey.
    Mono8 = 2,
}

impl PixelFormat {
    /// Bytes per pixel.
    pub fn bytes_per_pixel(self) -> usize {
        match self {
            PixelFormat::Rgb8 | PixelFormat::Bgr8 => 3,
            PixelFormat::Mono8 => 1,
        }
    }

    /// The ROS / Foxglove encoding name.
    pub fn encoding(self) -> &'static str {
        match self {
            PixelFormat::Rgb8 => "rgb8",
            PixelFormat::Bgr8 => "bgr8",
            PixelFormat::Mono8 => "mono8",
        }
    }

    /// From a ROS / Foxglove encoding name.
    pub fn from_encoding(name: &str) -> Option<PixelFormat> {
        match name {
            "rgb8" => Some(PixelFormat::Rgb8),
            "bgr8" => Some(PixelFormat::Bgr8),
            "mono8" => Some(PixelFormat::Mono8),
            _ => None,
        }
    }

    /// From its wire value.
    pub fn from_u32(value: u32) -> Option<PixelFormat> {
        [PixelFormat::Rgb8, PixelFormat::Bgr8, PixelFormat::Mono8]
            .into_iter()
            .find(|f| *f as u32 == value)
    }
}

/// Pixels of one image as they travel.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ImageData {
    /// Uncompressed rows (`stride` bytes each, `stride ≥ width · bytes per pixel`).
    Raw {
        /// Columns.
        width: u32,
        /// Rows.
        height: u32,
        /// Bytes per row.
        stride: u32,
        /// Layout.
        format: PixelFormat,
        /// Row-major bytes.
        data: Vec<u8>,
    },
    /// A JPEG file.
    Jpeg(Vec<u8>),
    /// A PNG file.
    Png(Vec<u8>),
}

/// Why an image cannot be turned into RGB pixels.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    /// Raw rows do not fit the stated size.
    #[error(
        "raw {width}×{height} {encoding} image with stride {stride} needs {needed} bytes, has {got}"
    )]
    RawSize {
        /// Columns.
        width: u32,
        /// Rows.
        height: u32,
        /// Pixel encoding.
        encoding: &'static str,
        /// Bytes per row.
        stride: u32,
        /// Bytes needed.
        needed: usize,
        /// Bytes present.
        got: usize,
    },
    /// The JPEG or PNG stream is corrupt or empty.
    #[error("cannot decode {format} image: {message}")]
    Codec {
        /// "JPEG" or "PNG".
        format: &'static str,
        /// The decoder's message.
        message: String,
    },
}

impl ImageData {
    /// The image as 8-bit RGB (decoding JPEG/PNG, reordering BGR, expanding
    /// grey, dropping row padding).
    pub fn to_rgb(&self) -> Result<image::RgbImage, DecodeError> {
        match self {
            ImageData::Raw {
                width,
                height,
                stride,
                format,
                data,
            } => {
                let bpp = format.bytes_per_pixel();
                let row = *width as usize * bpp;
                let needed = *stride as usize * (*height as usize).saturating_sub(1) + row;
                if (*stride as usize) < row || data.len() < needed || *width == 0 || *height == 0 {
                    return Err(DecodeError::RawSize {
                        width: *width,
                        height: *height,
                        encoding: format.encoding(),
                        stride: *stride,
                        needed,
                        got: data.len(),
                    });
                }
                let mut rgb = Vec::with_capacity(*width as usize * *height as usize * 3);
                for y in 0..*height as usize {
                    let line = &data[y * *stride as usize..][..row];
                    match format {
                        PixelFormat::Rgb8 => rgb.extend_from_slice(line),
                        PixelFormat::Bgr8 => line
                            .chunks_exact(3)
                            .for_each(|p| rgb.extend_from_slice(&[p[2], p[1], p[0]])),
                        PixelFormat::Mono8 => {
                            line.iter().for_each(|&g| rgb.extend_from_slice(&[g, g, g]))
                        }
                    }
                }
                Ok(image::RgbImage::from_raw(*width, *height, rgb)
                    .expect("buffer sized for width × height × 3"))
            }
            ImageData::Jpeg(bytes) => decode_jpeg(bytes),
            ImageData::Png(bytes) => decode(bytes, image::ImageFormat::Png, "PNG"),
        }
    }
}

impl ImageData {
    /// Width and height, from the header alone for JPEG and PNG (so a
    /// corrupt header claiming a huge image is caught before decoding).
    pub fn dimensions(&self) -> Result<(u32, u32), DecodeError> {
        let header = |bytes: &[u8], format, name| {
            image::ImageReader::with_format(std::io::Cursor::new(bytes), format)
                .into_dimensions()
                .map_err(|e| DecodeError::Codec {
                    format: name,
                    message: e.to_string(),
                })
        };
        match self {
            ImageData::Raw { width, height, .. } => Ok((*width, *height)),
            ImageData::Jpeg(bytes) => header(bytes, image::ImageFormat::Jpeg, "JPEG"),
            ImageData::Png(bytes) => header(bytes, image::ImageFormat::Png, "PNG"),
        }
    }
}

/// A JPEG decoded strictly: a stream cut short or with corrupt entropy data
/// is an error, not an image with a grey or smeared part.
fn decode_jpeg(bytes: &[u8]) -> Result<image::RgbImage, DecodeError> {
    use zune_core::bytestream::ZCursor;
    use zune_core::colorspace::ColorSpace;
    use zune_core::options::DecoderOptions;
    let corrupt = |message: String| DecodeError::Codec {
        format: "JPEG",
        message,
    };
    let options = DecoderOptions::default()
        .set_strict_mode(true)
        .jpeg_set_out_colorspace(ColorSpace::RGB);
    let mut decoder = zune_jpeg::JpegDecoder::new_with_options(ZCursor::new(bytes), options);
    let pixels = decoder.decode().map_err(|e| corrupt(e.to_string()))?;
    let (width, height) = decoder
        .dimensions()
        .ok_or_else(|| corrupt("no frame header".into()))?;
    let expected = width * height * 3;
    if pixels.len() != expected {
        return Err(corrupt(format!(
            "{} bytes of RGB for {width}×{height}",
            pixels.len()
        )));
    }
    Ok(
        image::RgbImage::from_raw(width as u32, height as u32, pixels)
            .expect("buffer sized for width × height × 3"),
    )
}

fn decode(
    bytes: &[u8],
    format: image::ImageFormat,
    name: &'static str,
) -> Result<image::RgbImage, DecodeError> {
    image::load_from_memory_with_format(bytes, format)
        .map(|image| image.to_rgb8())
        .map_err(|e| DecodeError::Codec {
            format: name,
            message: e.to_string(),
        })
}

impl ImageData {
    /// A 64-bit FNV-1a hash of the stored bytes, to compare frames across a
    /// transport or a recording without keeping their pixels.
    pub fn content_hash(&self) -> u64 {
        match self {
            ImageData::Raw { data, .. } | ImageData::Jpeg(data) | ImageData::Png(data) => {
                content_hash(data)
            }
        }
    }
}

/// 64-bit FNV-1a hash of bytes (see [`ImageData::content_hash`]).
pub fn content_hash(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |hash, &b| {
        (hash ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}

/// When and by which camera a frame was taken.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct FrameStamp {
    /// Index of the camera in the rig.
    pub camera: usize,
    /// Hardware trigger / frame counter, when the source has one.
    pub trigger: Option<u64>,
    /// Exposure time, ns since the Unix epoch (the camera's clock).
    pub exposure_ns: u64,
}

/// One camera image with its stamp.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Frame {
    /// Camera, trigger and time.
    pub stamp: FrameStamp,
    /// The pixels.
    pub image: ImageData,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn raw_layouts_convert_to_rgb() {
        let bgr = ImageData::Raw {
            width: 2,
            height: 1,
            stride: 8,
            format: PixelFormat::Bgr8,
            data: vec![1, 2, 3, 4, 5, 6, 0, 0],
        };
        assert_eq!(bgr.to_rgb().unwrap().as_raw(), &vec![3, 2, 1, 6, 5, 4]);
        let mono = ImageData::Raw {
            width: 1,
            height: 2,
            stride: 1,
            format: PixelFormat::Mono8,
            data: vec![9, 7],
        };
        assert_eq!(mono.to_rgb().unwrap().as_raw(), &vec![9, 9, 9, 7, 7, 7]);
    }

    #[test]
    fn bad_images_are_errors_not_panics() {
        let short = ImageData::Raw {
            width: 4,
            height: 4,
            stride: 12,
            format: PixelFormat::Rgb8,
            data: vec![0; 10],
        };
        assert!(matches!(
            short.to_rgb(),
            Err(DecodeError::RawSize {
                needed: 48,
                got: 10,
                ..
            })
        ));
        let empty = ImageData::Jpeg(vec![]);
        assert!(matches!(
            empty.to_rgb(),
            Err(DecodeError::Codec { format: "JPEG", .. })
        ));
    }

    /// A JPEG of a smooth pattern with detail, quality 90.
    fn sample_jpeg() -> Vec<u8> {
        let image = image::RgbImage::from_fn(160, 120, |x, y| {
            image::Rgb([
                (x * 3 % 256) as u8,
                (y * 5 % 256) as u8,
                ((x ^ y) % 256) as u8,
            ])
        });
        let mut bytes = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, 90)
            .encode_image(&image)
            .unwrap();
        bytes
    }

    #[test]
    fn jpeg_decodes_strictly() {
        let good = sample_jpeg();
        let rgb = ImageData::Jpeg(good.clone()).to_rgb().unwrap();
        assert_eq!(rgb.dimensions(), (160, 120));
        // Cut in half: the decoder must not fill the rest with grey.
        let half = ImageData::Jpeg(good[..good.len() / 2].to_vec());
        assert!(half.to_rgb().is_err(), "a truncated JPEG decoded");
        // 40 bytes of entropy data overwritten.
        let mut damaged = good.clone();
        let at = damaged.len() / 2;
        damaged[at..at + 40].fill(0xFF);
        assert!(
            ImageData::Jpeg(damaged).to_rgb().is_err(),
            "a damaged JPEG decoded"
        );
        // Random bytes in the entropy data often still decode (into a
        // garbled image): per-view checks and the other views catch those.
    }
}
