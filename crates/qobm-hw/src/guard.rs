//! Soft-limit guards around every stage. A move is checked against the rig's limits
//! **before** anything is sent to the device (refused with [`HwError::Limit`] naming the
//! limit), and a long move is split into commands of at most `max_step_um` each, so the
//! stage never travels further than the rig allows in one command.

use crate::{DeviceId, HwError, Result, XyStage, ZStage};

fn limit(device: &DeviceId, what: &str, value_um: f64, limit: String) -> HwError {
    HwError::Limit {
        device: device.clone(),
        what: what.to_string(),
        value_um,
        limit,
    }
}

/// The commands a move from `from` to `to` is split into: `n` equal steps of at most
/// `max_step` (distance `dist`).
fn steps(dist: f64, max_step: f64) -> usize {
    if dist <= 0.0 {
        return 0;
    }
    // A hair of tolerance so that a move of exactly k·max_step takes k commands.
    ((dist / max_step) * (1.0 - 1e-12)).ceil().max(1.0) as usize
}

/// A focus stage behind its soft limits `[min_um, max_um]` and largest step `max_step_um`.
pub struct GuardedZ {
    dev: Box<dyn ZStage>,
    min_um: f64,
    max_um: f64,
    max_step_um: f64,
    /// Last position read or commanded (None until first needed).
    at_um: Option<f64>,
}

impl GuardedZ {
    /// Wraps `dev` (limits in µm of stage travel).
    pub fn new(dev: Box<dyn ZStage>, min_um: f64, max_um: f64, max_step_um: f64) -> GuardedZ {
        GuardedZ {
            dev,
            min_um,
            max_um,
            max_step_um,
            at_um: None,
        }
    }

    /// The device's id.
    pub fn id(&self) -> &DeviceId {
        self.dev.id()
    }

    /// Checks a target without moving: `Err(Limit)` if it is outside `[min_um, max_um]`.
    pub fn check(&self, z_um: f64) -> Result<()> {
        if !(z_um.is_finite() && z_um >= self.min_um && z_um <= self.max_um) {
            return Err(limit(
                self.dev.id(),
                "target z",
                z_um,
                format!("[min_um = {}, max_um = {}]", self.min_um, self.max_um),
            ));
        }
        Ok(())
    }

    /// The stage position, µm (read from the device once, then tracked).
    pub fn position_um(&mut self) -> Result<f64> {
        match self.at_um {
            Some(z) => Ok(z),
            None => {
                let z = self.dev.position_um()?;
                self.at_um = Some(z);
                Ok(z)
            }
        }
    }

    /// Moves to `z_um`: the target is checked first (nothing is sent if it is outside the
    /// limits), then the move goes out as commands of at most `max_step_um`. Returns the
    /// number of commands sent.
    pub fn move_to_um(&mut self, z_um: f64) -> Result<usize> {
        self.check(z_um)?;
        let from = self.position_um()?;
        let n = steps((z_um - from).abs(), self.max_step_um);
        for k in 1..=n {
            let next = if k == n {
                z_um
            } else {
                from + (z_um - from) * k as f64 / n as f64
            };
            let prev = self.at_um.unwrap_or(from);
            if (next - prev).abs() > self.max_step_um * (1.0 + 1e-9) {
                return Err(limit(
                    self.dev.id(),
                    "step",
                    next - prev,
                    format!("max_step_um = {}", self.max_step_um),
                ));
            }
            // The position is unknown while a command is under way.
            self.at_um = None;
            self.dev.move_to_um(next)?;
            self.at_um = Some(next);
        }
        Ok(n)
    }

    /// Stops the stage now.
    pub fn stop(&mut self) -> Result<()> {
        self.at_um = None;
        self.dev.stop()
    }
}

/// An xy stage behind its soft limits and largest (Euclidean) step.
pub struct GuardedXy {
    dev: Box<dyn XyStage>,
    x: [f64; 2],
    y: [f64; 2],
    max_step_um: f64,
    at_um: Option<[f64; 2]>,
}

impl GuardedXy {
    /// Wraps `dev` with limits `x = [min, max]`, `y = [min, max]` µm.
    pub fn new(dev: Box<dyn XyStage>, x: [f64; 2], y: [f64; 2], max_step_um: f64) -> GuardedXy {
        GuardedXy {
            dev,
            x,
            y,
            max_step_um,
            at_um: None,
        }
    }

    /// The device's id.
    pub fn id(&self) -> &DeviceId {
        self.dev.id()
    }

    /// Checks a target without moving.
    pub fn check(&self, xy_um: [f64; 2]) -> Result<()> {
        for (v, [lo, hi], what, name) in [
            (xy_um[0], self.x, "target x", "x_um"),
            (xy_um[1], self.y, "target y", "y_um"),
        ] {
            if !(v.is_finite() && v >= lo && v <= hi) {
                return Err(limit(
                    self.dev.id(),
                    what,
                    v,
                    format!("[min_{name} = {lo}, max_{name} = {hi}]"),
                ));
            }
        }
        Ok(())
    }

    /// Moves to `xy_um` (checked first, then split into steps of at most `max_step_um`).
    pub fn move_to_um(&mut self, xy_um: [f64; 2]) -> Result<usize> {
        self.check(xy_um)?;
        let from = match self.at_um {
            Some(p) => p,
            None => self.dev.position_um()?,
        };
        let d = ((xy_um[0] - from[0]).powi(2) + (xy_um[1] - from[1]).powi(2)).sqrt();
        let n = steps(d, self.max_step_um);
        for k in 1..=n {
            let t = k as f64 / n as f64;
            let next = if k == n {
                xy_um
            } else {
                [
                    from[0] + (xy_um[0] - from[0]) * t,
                    from[1] + (xy_um[1] - from[1]) * t,
                ]
            };
            self.at_um = None;
            self.dev.move_to_um(next)?;
            self.at_um = Some(next);
        }
        Ok(n)
    }

    /// Stops the stage now.
    pub fn stop(&mut self) -> Result<()> {
        self.at_um = None;
        self.dev.stop()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::{Arc, Mutex};

    struct Log {
        id: DeviceId,
        at: f64,
        sent: Arc<Mutex<Vec<f64>>>,
    }
    impl ZStage for Log {
        fn id(&self) -> &DeviceId {
            &self.id
        }
        fn position_um(&mut self) -> Result<f64> {
            Ok(self.at)
        }
        fn move_to_um(&mut self, z: f64) -> Result<()> {
            self.sent.lock().unwrap().push(z);
            self.at = z;
            Ok(())
        }
        fn stop(&mut self) -> Result<()> {
            Ok(())
        }
    }

    #[test]
    fn long_moves_are_split_and_out_of_range_targets_send_nothing() {
        let sent = Arc::new(Mutex::new(Vec::new()));
        let dev = Log {
            id: DeviceId::new("focus", "test", "-"),
            at: 0.0,
            sent: sent.clone(),
        };
        let mut g = GuardedZ::new(Box::new(dev), -50.0, 50.0, 10.0);
        assert_eq!(g.move_to_um(35.0).unwrap(), 4);
        let s = sent.lock().unwrap().clone();
        assert_eq!(s.len(), 4);
        let mut prev = 0.0;
        for z in &s {
            assert!((z - prev).abs() <= 10.0 + 1e-9, "{s:?}");
            prev = *z;
        }
        assert_eq!(*s.last().unwrap(), 35.0);
        assert_eq!(g.move_to_um(45.0).unwrap(), 1, "exactly one max step");
        let e = g.move_to_um(50.5).unwrap_err();
        assert!(matches!(e, HwError::Limit { .. }), "{e}");
        assert!(e.to_string().contains("max_um = 50"), "{e}");
        assert_eq!(
            sent.lock().unwrap().len(),
            5,
            "nothing sent for the refused move"
        );
        assert!(g.move_to_um(f64::NAN).is_err());
    }
}
