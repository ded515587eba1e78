//! Mono8 images: an owned buffer ([`GrayImage`]) and a borrowed view ([`ImageView`]).
//!
//! Pixel `(x, y)` (column `x`, row `y`) lives at byte `y * stride + x`; rows may be padded
//! (`stride >= width`), as V4L2 and bag buffers often are, so a view can wrap a camera buffer
//! without copying. Coordinates used by the tracker put the centre of pixel `(x, y)` at the real
//! point `(x, y)` (OpenCV's convention).

use super::TrackError;

/// An owned 8-bit grey image with a row stride.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct GrayImage {
    data: Vec<u8>,
    width: usize,
    height: usize,
    stride: usize,
}

impl GrayImage {
    /// A black image of `width x height` with `stride == width`.
    pub fn new(width: usize, height: usize) -> Self {
        Self {
            data: vec![0; width * height],
            width,
            height,
            stride: width,
        }
    }

    /// Wraps an existing buffer; fails if it is too short for `height` rows of `stride` bytes
    /// (the last row only needs `width` bytes) or if `stride < width`.
    pub fn from_vec(
        width: usize,
        height: usize,
        stride: usize,
        data: Vec<u8>,
    ) -> Result<Self, TrackError> {
        check_layout(data.len(), width, height, stride)?;
        Ok(Self {
            data,
            width,
            height,
            stride,
        })
    }

    /// An image whose pixel `(x, y)` is `f(x, y)`.
    pub fn from_fn(width: usize, height: usize, mut f: impl FnMut(usize, usize) -> u8) -> Self {
        let mut img = Self::new(width, height);
        for y in 0..height {
            for (x, px) in img.row_mut(y).iter_mut().enumerate() {
                *px = f(x, y);
            }
        }
        img
    }

    /// Width in pixels.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Height in pixels.
    pub fn height(&self) -> usize {
        self.height
    }

    /// Bytes between the starts of two consecutive rows.
    pub fn stride(&self) -> usize {
        self.stride
    }

    /// The raw buffer (rows `stride` apart).
    pub fn data(&self) -> &[u8] {
        &self.data
    }

    /// Row `y` (`width` bytes). Panics if `y >= height`, like slice indexing.
    pub fn row(&self, y: usize) -> &[u8] {
        let start = y * self.stride;
        &self.data[start..start + self.width]
    }

    /// Mutable row `y` (`width` bytes). Panics if `y >= height`, like slice indexing.
    pub fn row_mut(&mut self, y: usize) -> &mut [u8] {
        let start = y * self.stride;
        &mut self.data[start..start + self.width]
    }

    /// Pixel `(x, y)`, or `None` outside the image.
    pub fn get(&self, x: usize, y: usize) -> Option<u8> {
        self.view().get(x, y)
    }

    /// A borrowed view of the whole image.
    pub fn view(&self) -> ImageView<'_> {
        ImageView {
            data: &self.data,
            width: self.width,
            height: self.height,
            stride: self.stride,
        }
    }
}

/// A borrowed mono8 image (for example a camera's mmap buffer).
#[derive(Clone, Copy, Debug)]
pub struct ImageView<'a> {
    data: &'a [u8],
    width: usize,
    height: usize,
    stride: usize,
}

impl<'a> ImageView<'a> {
    /// Wraps `data`; same layout rules as [`GrayImage::from_vec`].
    pub fn new(
        data: &'a [u8],
        width: usize,
        height: usize,
        stride: usize,
    ) -> Result<Self, TrackError> {
        check_layout(data.len(), width, height, stride)?;
        Ok(Self {
            data,
            width,
            height,
            stride,
        })
    }

    /// Width in pixels.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Height in pixels.
    pub fn height(&self) -> usize {
        self.height
    }

    /// Bytes between the starts of two consecutive rows.
    pub fn stride(&self) -> usize {
        self.stride
    }

    /// Row `y` (`width` bytes). Panics if `y >= height`, like slice indexing.
    pub fn row(&self, y: usize) -> &'a [u8] {
        let start = y * self.stride;
        &self.data[start..start + self.width]
    }

    /// Pixel `(x, y)`, or `None` outside the image.
    pub fn get(&self, x: usize, y: usize) -> Option<u8> {
        if x < self.width && y < self.height {
            self.data.get(y * self.stride + x).copied()
        } else {
            None
        }
    }
}

fn check_layout(len: usize, width: usize, height: usize, stride: usize) -> Result<(), TrackError> {
    if stride < width {
        return Err(TrackError::InvalidImage("stride is smaller than width"));
    }
    let needed = match height {
        0 => 0,
        h => (h - 1)
            .checked_mul(stride)
            .and_then(|n| n.checked_add(width))
            .ok_or(TrackError::InvalidImage("image size overflows"))?,
    };
    if len < needed {
        return Err(TrackError::InvalidImage(
            "buffer is shorter than height rows of stride bytes",
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout_is_checked() {
        assert!(GrayImage::from_vec(4, 3, 5, vec![0; 14]).is_ok());
        assert!(GrayImage::from_vec(4, 3, 5, vec![0; 13]).is_err());
        assert!(GrayImage::from_vec(4, 3, 3, vec![0; 100]).is_err());
        assert!(ImageView::new(&[], 0, 0, 0).is_ok());
    }

    #[test]
    fn strided_rows_and_pixels() {
        let data: Vec<u8> = (0..15).collect();
        let img = GrayImage::from_vec(4, 3, 5, data).unwrap();
        assert_eq!(img.row(1), &[5, 6, 7, 8]);
        assert_eq!(img.get(3, 2), Some(13));
        assert_eq!(img.get(4, 2), None);
        assert_eq!(img.view().get(0, 3), None);
        let f = GrayImage::from_fn(3, 2, |x, y| (10 * y + x) as u8);
        assert_eq!(f.view().row(1), &[10, 11, 12]);
    }
}
