//! An ASI MS-2000 xy stage (MS-2000 Operation and Programming Manual): `M X= Y=`,
//! `W X Y`, `/`, `HALT`; commands end in `\r`, replies in `\r\n`, positions in 0.1 µm.
//! Unknown commands get `:N-1`, as on the controller.

use std::time::{Duration, Instant};

use super::motion::Axis;
use super::{Fault, Model};

/// Wire units per µm.
const UNITS_PER_UM: f64 = 10.0;

/// The emulated controller's X and Y axes.
#[derive(Debug, Clone)]
pub struct AsiMs2000Model {
    axes: [Axis; 2],
    units_per_s: f64,
    settle: Duration,
}

impl AsiMs2000Model {
    /// A stage at (0, 0) moving at `speed_um_per_s` on each axis, busy for `settle_ms`
    /// after arriving.
    pub fn new(speed_um_per_s: f64, settle_ms: u64) -> AsiMs2000Model {
        AsiMs2000Model {
            axes: [Axis::new(0.0), Axis::new(0.0)],
            units_per_s: (speed_um_per_s * UNITS_PER_UM).max(1.0),
            settle: Duration::from_millis(settle_ms),
        }
    }

    /// Position now, µm.
    pub fn position_um(&self) -> [f64; 2] {
        let now = Instant::now();
        self.axes.each_ref().map(|a| a.position(now) / UNITS_PER_UM)
    }

    /// Whether either axis is moving (or settling, or stalled).
    pub fn busy(&self) -> bool {
        let now = Instant::now();
        self.axes.iter().any(|a| a.busy(now))
    }

    /// Puts the stage at `xy_um` at once (a hand on the joystick).
    pub fn stage_at_um(&mut self, xy_um: [f64; 2]) {
        for (a, v) in self.axes.iter_mut().zip(xy_um) {
            a.set((v * UNITS_PER_UM).round());
        }
    }

    /// Starts a move to `xy_um` as `M` would, without a fault.
    pub fn start_move_um(&mut self, xy_um: [f64; 2]) {
        let now = Instant::now();
        for (a, v) in self.axes.iter_mut().zip(xy_um) {
            let t = (v * UNITS_PER_UM).round();
            a.start(now, t, t, self.units_per_s, self.settle, Fault::None);
        }
    }

    fn command(&mut self, line: &str, now: Instant, fault: Fault) -> String {
        let up = line.trim().to_ascii_uppercase();
        let words: Vec<&str> = up.split_whitespace().collect();
        match words.as_slice() {
            ["/"] => if self.moving(now) { "B" } else { "N" }.to_string(),
            ["W", "X", "Y"] => {
                let p = self.axes.each_ref().map(|a| a.position(now).round() as i64);
                format!(":A {} {}", p[0], p[1])
            }
            ["HALT"] => {
                let was = self.moving(now);
                self.axes.iter_mut().for_each(|a| a.stop(now));
                if was { ":A" } else { ":N-21" }.to_string()
            }
            ["M", args @ ..] if !args.is_empty() => {
                let mut targets = [None, None];
                for a in args {
                    let parsed = match a.split_once('=') {
                        Some(("X", v)) => v.parse::<f64>().ok().map(|v| (0, v)),
                        Some(("Y", v)) => v.parse::<f64>().ok().map(|v| (1, v)),
                        _ => None,
                    };
                    match parsed {
                        Some((k, v)) if v.is_finite() => targets[k] = Some(v),
                        // "parameter out of range / not understood"
                        _ => return ":N-4".to_string(),
                    }
                }
                for (a, t) in self.axes.iter_mut().zip(targets) {
                    if let Some(t) = t {
                        a.start(now, t, t, self.units_per_s, self.settle, fault);
                    }
                }
                ":A".to_string()
            }
            _ => ":N-1".to_string(),
        }
    }
}

impl Model for AsiMs2000Model {
    fn handle(&mut self, input: &mut Vec<u8>, now: Instant, fault: Fault) -> Vec<Vec<u8>> {
        let mut out = Vec::new();
        while let Some(k) = input.iter().position(|&b| b == b'\r' || b == b'\n') {
            let line: Vec<u8> = input.drain(..=k).collect();
            let text = String::from_utf8_lossy(&line[..k]).to_string();
            if text.trim().is_empty() {
                continue; // the \n of a \r\n, or a bare return
            }
            let mut r = self.command(&text, now, fault).into_bytes();
            r.extend_from_slice(b"\r\n");
            out.push(r);
        }
        out
    }

    fn moving(&self, now: Instant) -> bool {
        self.axes.iter().any(|a| a.busy(now))
    }

    fn driver(&self) -> &'static str {
        "asi-ms2000"
    }
}
