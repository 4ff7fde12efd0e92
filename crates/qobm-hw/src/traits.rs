//! The device traits. Calls block until done or until the device's timeout, and return a
//! typed [`HwError`] naming the device and port.

use crate::{DeviceId, Result};

/// An LED controller with up to 8 output channels, switched as a bit mask.
pub trait Leds: Send {
    /// Which device this is.
    fn id(&self) -> &DeviceId;
    /// Sets the output pattern: bit `i` set = channel `i` lit (logical level; a driver
    /// with inverted wiring sends the complement).
    fn set_pattern(&mut self, mask: u8) -> Result<()>;
    /// Reads the pattern back from the device (logical level).
    fn pattern(&mut self) -> Result<u8>;
    /// Every LED off. Called on error, abort and drop paths: must be safe to call twice.
    fn all_off(&mut self) -> Result<()> {
        self.set_pattern(0)
    }
}

/// A motorised focus (z) stage, in µm of stage travel.
pub trait ZStage: Send {
    /// Which device this is.
    fn id(&self) -> &DeviceId;
    /// The current position, µm.
    fn position_um(&mut self) -> Result<f64>;
    /// Moves to `z_um` and blocks until the stage has arrived (within its resolution) and
    /// is no longer busy, or fails with a timeout or stall error. Soft limits are checked
    /// by the caller's guard before this is called.
    fn move_to_um(&mut self, z_um: f64) -> Result<()>;
    /// Stops any motion now.
    fn stop(&mut self) -> Result<()>;
}

/// A motorised xy stage, in µm.
pub trait XyStage: Send {
    /// Which device this is.
    fn id(&self) -> &DeviceId;
    /// The current position `[x, y]`, µm.
    fn position_um(&mut self) -> Result<[f64; 2]>;
    /// Moves to `[x, y]` µm and blocks until arrived, or fails with a timeout or stall.
    fn move_to_um(&mut self, xy_um: [f64; 2]) -> Result<()>;
    /// Stops any motion now.
    fn stop(&mut self) -> Result<()>;
}

/// One camera frame: row-major `[y, x]` pixels in ADU.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
    /// `height * width` pixels, row-major.
    pub pixels: Vec<u16>,
}

/// A camera (or a source of frames such as a folder a vendor program writes into).
pub trait Camera: Send {
    /// Which device this is.
    fn id(&self) -> &DeviceId;
    /// Frame shape `[height, width]`.
    fn shape(&self) -> [usize; 2];
    /// Sets the exposure, ms.
    fn set_exposure_ms(&mut self, ms: f64) -> Result<()>;
    /// Takes (or waits for) the next frame.
    fn snap(&mut self) -> Result<Frame>;
}
