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
