//! An Arduino with Micro-Manager's `MM-Ard` firmware (`AOTFcontroller.ino`), the part
//! that switches pins 8–13: commands 1, 2, 20, 21, 30, 31. Other bytes are ignored, as
//! the firmware's `switch` ignores them.

use std::time::Instant;

use super::{Fault, Model};

/// The emulated board: `PORTB` (pins 8–13) and the blanking flag.
#[derive(Debug, Clone)]
pub struct MmArduino {
    portb: u8,
    blanking: bool,
    version: u32,
    commands: usize,
}

impl MmArduino {
    /// A board as after reset: all pins low, firmware version 2.
    pub fn new() -> MmArduino {
        MmArduino {
            portb: 0,
            blanking: false,
            version: 2,
            commands: 0,
        }
    }

    /// The same with another reported version (to test the version check).
    pub fn with_version(version: u32) -> MmArduino {
        MmArduino {
            version,
            ..MmArduino::new()
        }
    }

    /// The output pins' levels (bit 0 = pin 8), as on the wire: an inverted driver's
    /// "all off" is `0x3f` here.
    pub fn pins(&self) -> u8 {
        self.portb
    }

    /// Whether blanking mode is on.
    pub fn blanking(&self) -> bool {
        self.blanking
    }

    /// How many commands the board has carried out.
    pub fn commands(&self) -> usize {
        self.commands
    }
}

impl Default for MmArduino {
    fn default() -> MmArduino {
        MmArduino::new()
    }
}

impl Model for MmArduino {
    fn handle(&mut self, input: &mut Vec<u8>, _now: Instant, _fault: Fault) -> Vec<Vec<u8>> {
        let mut out = Vec::new();
        let mut i = 0;
        while i < input.len() {
            let used = match input[i] {
                1 => {
                    // waits for the pattern byte (the firmware's waitForSerial)
                    let Some(&p) = input.get(i + 1) else { break };
                    // `currentPattern_ & B00111111`; PORTB only while not blanking
                    if !self.blanking {
                        self.portb = p & 0x3F;
                    }
                    out.push(vec![1]);
                    2
                }
                2 => {
                    out.push(vec![2, self.portb]);
                    1
                }
                20 => {
                    // blanking with the TTL input idle low (blankOnHigh_ = false): dark
                    self.blanking = true;
                    self.portb = 0;
                    out.push(vec![20]);
                    1
                }
                21 => {
                    self.blanking = false;
                    out.push(vec![21]);
                    1
                }
                30 => {
                    out.push(b"MM-Ard\r\n".to_vec());
                    1
                }
                31 => {
                    out.push(format!("{}\r\n", self.version).into_bytes());
                    1
                }
                _ => 1,
            };
            self.commands += 1;
            i += used;
        }
        input.drain(..i);
        out
    }

    fn driver(&self) -> &'static str {
        "mm-arduino"
    }
}
