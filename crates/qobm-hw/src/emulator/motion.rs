//! One emulated motor axis: moves at constant speed in simulated (wall-clock) time.

use std::time::{Duration, Instant};

use super::Fault;

/// Where a [`Fault::Stall`]ed move stops, as a fraction of the way.
const STALL_FRACTION: f64 = 1.0 / 3.0;
/// Speed factor of a [`Fault::Slow`] move.
const SLOW_FACTOR: f64 = 0.1;

/// An axis position in device units (counts, 0.1 µm), moving linearly to a target.
#[derive(Debug, Clone)]
pub(crate) struct Axis {
    from: f64,
    to: f64,
    start: Instant,
    /// Device units per second of this move.
    speed: f64,
    /// Where the move ends (the target, or the stall point).
    end: f64,
    /// Busy until this long after reaching `end` (the controller settling).
    settle: Duration,
    stalled: bool,
}

impl Axis {
    pub(crate) fn new(at: f64) -> Axis {
        Axis {
            from: at,
            to: at,
            start: Instant::now(),
            speed: 1.0,
            end: at,
            settle: Duration::ZERO,
            stalled: false,
        }
    }

    /// Starts a move from the current position to `to` at `speed` units/s, ending at `end`
    /// (the target, or a unit short of it as real controllers do), under `fault`.
    pub(crate) fn start(
        &mut self,
        now: Instant,
        to: f64,
        end: f64,
        speed: f64,
        settle: Duration,
        fault: Fault,
    ) {
        let from = self.position(now);
        let stalled = fault == Fault::Stall && (to - from).abs() > 2.0;
        *self = Axis {
            from,
            to,
            start: now,
            speed: if fault == Fault::Slow {
                speed * SLOW_FACTOR
            } else {
                speed
            },
            end: if stalled {
                from + (to - from) * STALL_FRACTION
            } else {
                end
            },
            settle,
            stalled,
        };
    }

    /// Position at `now`, device units (fractional while moving).
    pub(crate) fn position(&self, now: Instant) -> f64 {
        let t = now.saturating_duration_since(self.start).as_secs_f64();
        let travelled = self.speed * t;
        let span = self.end - self.from;
        if travelled >= span.abs() {
            self.end
        } else {
            self.from + span.signum() * travelled
        }
    }

    /// Busy while moving, settling, or stalled.
    pub(crate) fn busy(&self, now: Instant) -> bool {
        if self.stalled {
            return true;
        }
        let travel = Duration::from_secs_f64((self.end - self.from).abs() / self.speed);
        now.saturating_duration_since(self.start) < travel + self.settle
    }

    /// Stops where the axis is now.
    pub(crate) fn stop(&mut self, now: Instant) {
        let at = self.position(now);
        *self = Axis::new(at);
    }

    /// Sets the position without moving (a counter reset).
    pub(crate) fn set(&mut self, at: f64) {
        *self = Axis::new(at);
    }

    /// The target of the last move.
    pub(crate) fn target(&self) -> f64 {
        self.to
    }
}
