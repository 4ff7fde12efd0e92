//! `qobm emulate arduino-led|mcm3001|xy [--fault NAME] [--speed-um-per-s F]`: one device
//! emulator on a pseudo-terminal, for trying a rig (or a driver) without hardware. The
//! first line on stdout is the port to open; the exchanged bytes are logged (`-v`).

use std::io::Write;
use std::time::Duration;

/// Which device to emulate.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Device {
    /// LEDs on an Arduino with Micro-Manager's MM-Ard firmware (57600 baud).
    ArduinoLed,
    /// Thorlabs MCM3001 focus controller with a ZFM2020 stage (460800 baud).
    Mcm3001,
    /// ASI MS-2000 xy stage (9600 baud).
    Xy,
}

/// Arguments of `qobm emulate`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The device.
    #[arg(value_enum)]
    pub device: Device,
    /// A fault injected from the start: none, no-reply, garbage, truncated, disconnect
    /// (hang up mid-move), stall (stage stops a third of the way), slow (a tenth of the
    /// speed).
    #[arg(long, default_value = "none", value_parser = parse_fault)]
    pub fault: Fault,
    /// Stage speed, µm/s (mcm3001, xy).
    #[arg(long, default_value_t = 1000.0)]
    pub speed_um_per_s: f64,
    /// How long a stage stays busy after arriving, ms (mcm3001, xy).
    #[arg(long, default_value_t = 20)]
    pub settle_ms: u64,
}

#[cfg(unix)]
pub use qobm_hw::emulator::Fault;

#[cfg(not(unix))]
/// Faults exist only where emulators do (Unix).
pub type Fault = String;

#[cfg(unix)]
fn parse_fault(s: &str) -> Result<Fault, String> {
    s.parse()
}

#[cfg(not(unix))]
fn parse_fault(s: &str) -> Result<Fault, String> {
    Ok(s.to_string())
}

/// Starts the emulator, prints its port, serves until Ctrl-C or SIGTERM.
#[cfg(unix)]
pub fn run(args: Args, g: &crate::Global) -> anyhow::Result<()> {
    use qobm_hw::emulator::{AsiMs2000Model, Emulator, Mcm3000Model, MmArduino};
    use qobm_hw::serial::ZFM2020_UM_PER_COUNT;
    let v = args.speed_um_per_s;
    anyhow::ensure!(
        v.is_finite() && v > 0.0,
        "--speed-um-per-s {v}: must be a positive number of µm/s"
    );
    match args.device {
        Device::ArduinoLed => serve(Emulator::start(MmArduino::new())?, &args, g),
        Device::Mcm3001 => serve(
            Emulator::start(Mcm3000Model::new(ZFM2020_UM_PER_COUNT, v, args.settle_ms))?,
            &args,
            g,
        ),
        Device::Xy => serve(
            Emulator::start(AsiMs2000Model::new(v, args.settle_ms))?,
            &args,
            g,
        ),
    }
}

#[cfg(unix)]
fn serve<M: qobm_hw::emulator::Model>(
    emu: qobm_hw::emulator::Emulator<M>,
    args: &Args,
    g: &crate::Global,
) -> anyhow::Result<()> {
    use qobm_hw::emulator::Dir;
    emu.set_fault(args.fault);
    let mut out = std::io::stdout().lock();
    writeln!(out, "{}", emu.path())?;
    out.flush()?;
    drop(out);
    tracing::info!(
        "emulating {:?} on {} (fault: {}); Ctrl-C to stop",
        args.device,
        emu.path(),
        args.fault.name()
    );
    let mut shown = 0;
    let mut hung_up = false;
    while !g.job.is_cancelled() {
        std::thread::sleep(Duration::from_millis(20));
        let log = emu.log();
        for e in log.iter().skip(shown) {
            let arrow = if e.dir == Dir::Received { "<-" } else { "->" };
            let hex: Vec<String> = e.bytes.iter().map(|b| format!("{b:02x}")).collect();
            tracing::debug!("{:>9.3} s {arrow} {}", e.at.as_secs_f64(), hex.join(" "));
        }
        shown = log.len();
        if !hung_up && !emu.is_connected() {
            hung_up = true;
            tracing::warn!("the emulator hung up (injected fault); Ctrl-C to exit");
        }
    }
    tracing::info!("stopped");
    Ok(())
}

/// Emulators need pseudo-terminals.
#[cfg(not(unix))]
pub fn run(_args: Args, _g: &crate::Global) -> anyhow::Result<()> {
    anyhow::bail!("qobm emulate needs pseudo-terminals (Linux, macOS)")
}
