//! Images: decoding (JPEG with libjpeg-turbo's pixels, [`jpeg`]; PNG and the rest through the
//! `image` crate; EXIF), the gray and RGB images the extractors take, and resizing.
//!
//! Nothing here knows about features: `features` takes these images and extracts.

mod decode;
pub mod exif;
pub mod gray;
pub mod jpeg;
pub(crate) mod resize;
pub mod turn;

pub use decode::{
    RgbSource, decode, load_gray, load_gray_with, load_rgb, load_rgb_source,
    load_rgb_source_reduced, load_rgb_with,
};

/// A grayscale image with values in 0..255, row-major.
#[derive(Debug, Clone)]
pub struct GrayImage {
    pub width: u32,
    pub height: u32,
    pub data: Vec<f32>,
}

/// The largest image decoded, in pixels (a 40 Mpx RGB image takes 120 MB decoded); larger
/// ones are refused from their header, before any pixel is read.
pub const MAX_IMAGE_PIXELS: u64 = 40_000_000;

/// An RGB image, channel-major (3 x height x width), values in 0..1.
#[derive(Debug, Clone)]
pub struct RgbImage {
    pub width: u32,
    pub height: u32,
    pub data: Vec<f32>,
}
