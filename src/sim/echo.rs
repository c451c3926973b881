//! How the balls' echo is drawn, as a family: the classic drawing (today's default) or a
//! coherent pulse-echo model with a probe's frequency, the ball's reflectivity (from
//! unsaturated to clipped plateaus), speckle on the echo, a comet tail from none to
//! strong, the medium above the ball from gel to tissue, and time-gain compensation.
//! These are the parameters and their `--echo` grammar; [`super::pulse`] draws the
//! pulse-echo model, [`super::ultrasound`] the classic one. Uses nothing of the crate.

use serde::{Deserialize, Serialize};

/// Speed of sound in soft tissue and in steel (m/s): a ball's internal reverberation
/// repeats every `2R · c_tissue / c_steel` of apparent depth.
pub(crate) const C_TISSUE: f64 = 1540.0;
pub(crate) const C_STEEL: f64 = 5900.0;

/// How a simulated dataset's balls are drawn.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "model", rename_all = "lowercase")]
pub enum EchoModel {
    /// The original drawing (the default): a cap echo never clipped (peak ≈ 237/255), no
    /// speckle on it, dark gel above, a comet tail always.
    Classic,
    /// The coherent pulse-echo model ([`super::pulse`]).
    Pulse(PulseEcho),
}

/// The pulse-echo model's parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PulseEcho {
    /// Centre frequency, MHz (3–12): sets the axial and lateral PSF.
    pub frequency_mhz: f64,
    /// The cap echo's peak amplitude over the tissue's mean echo, dB (the classic
    /// drawing's ball is at 23 dB; clipping starts near 26.5 dB with the default
    /// compression, and at 60 dB a 3 MHz echo is clipped over ~8 px).
    pub gain_db: f64,
    /// Speckle multiplying the echo, 0 (none) to 1 (fully developed).
    pub speckle: f64,
    /// First reverberation of the comet tail against the cap echo, dB; `None`: no tail.
    pub tail_db: Option<f64>,
    /// Each later reverberation's loss, dB.
    pub tail_decay_db: f64,
    /// Echogenicity of the medium above the skin against tissue: 0.03 gel … 0.9 tissue.
    pub background: f64,
    /// Net depth gain (time-gain compensation against attenuation), dB per cm about the
    /// image's middle row.
    pub tgc_db_per_cm: f64,
    /// Log-compression dynamic range, dB.
    pub dynamic_range_db: f64,
    /// Specular acceptance α₀ of the sphere's surface, rad.
    pub acceptance_rad: f64,
}

impl Default for PulseEcho {
    /// A 5 MHz probe, the classic drawing's brightness, a comet tail, gel above.
    fn default() -> Self {
        PulseEcho {
            frequency_mhz: 5.0,
            gain_db: 23.0,
            speckle: 0.0,
            tail_db: Some(-3.0),
            tail_decay_db: 2.9,
            background: 0.03,
            tgc_db_per_cm: 0.0,
            dynamic_range_db: 50.0,
            acceptance_rad: 0.3,
        }
    }
}

impl EchoModel {
    /// Applies a `--echo` specification on top of `self`: `classic`, or `pulse` and/or
    /// `key=value` pairs, comma-separated (`pulse,mhz=4,gain=45,tail=none`). Keys: `mhz`,
    /// `gain` (dB), `speckle` (0–1), `tail` (dB or `none`), `tail_decay` (dB), `background`
    /// (0.03 gel … 0.9 tissue), `tgc` (dB/cm), `dr` (dB), `acceptance` (rad). Keys turn a
    /// classic model into the pulse-echo one.
    pub fn with_spec(&self, spec: &str) -> Result<EchoModel, String> {
        let mut pulse = match self {
            EchoModel::Pulse(p) => *p,
            EchoModel::Classic => PulseEcho::default(),
        };
        let mut classic = matches!(self, EchoModel::Classic);
        for item in spec.split(',').map(str::trim).filter(|s| !s.is_empty()) {
            let Some((key, value)) = item.split_once('=') else {
                match item {
                    "classic" => classic = true,
                    "pulse" => classic = false,
                    other => {
                        return Err(format!(
                            "unknown echo model {other:?} (classic, pulse, or key=value)"
                        ))
                    }
                }
                continue;
            };
            classic = false;
            let (key, value) = (key.trim(), value.trim());
            let num = || -> Result<f64, String> {
                value
                    .parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite())
                    .ok_or_else(|| format!("echo `{key}`: {value:?} is not a number"))
            };
            match key {
                "mhz" => pulse.frequency_mhz = num()?,
                "gain" => pulse.gain_db = num()?,
                "speckle" => pulse.speckle = num()?,
                "tail" if value == "none" => pulse.tail_db = None,
                "tail" => pulse.tail_db = Some(num()?),
                "tail_decay" => pulse.tail_decay_db = num()?,
                "background" => pulse.background = num()?,
                "tgc" => pulse.tgc_db_per_cm = num()?,
                "dr" => pulse.dynamic_range_db = num()?,
                "acceptance" => pulse.acceptance_rad = num()?,
                other => {
                    return Err(format!(
                        "unknown echo key {other:?} (mhz, gain, speckle, tail, tail_decay, background, tgc, dr, acceptance)"
                    ))
                }
            }
        }
        if classic {
            return Ok(EchoModel::Classic);
        }
        pulse.validate()?;
        Ok(EchoModel::Pulse(pulse))
    }

    /// One line for people.
    pub fn describe(&self) -> String {
        match self {
            EchoModel::Classic => "classic".into(),
            EchoModel::Pulse(p) => format!(
                "pulse {:.1} MHz, gain {:.0} dB, speckle {:.2}, tail {}, background {:.2}, tgc {:+.1} dB/cm, dr {:.0} dB",
                p.frequency_mhz,
                p.gain_db,
                p.speckle,
                p.tail_db
                    .map_or("none".to_string(), |t| format!("{t:.0} dB (−{:.1} dB/bounce)", p.tail_decay_db)),
                p.background,
                p.tgc_db_per_cm,
                p.dynamic_range_db
            ),
        }
    }
}

impl PulseEcho {
    /// Axial and lateral PSF σ, mm.
    pub fn psf_mm(&self) -> [f64; 2] {
        [0.55 / self.frequency_mhz, 0.92 / self.frequency_mhz]
    }

    /// Checks the parameters' ranges; the error names the parameter.
    pub fn validate(&self) -> Result<(), String> {
        let check = |name: &str, v: f64, lo: f64, hi: f64| {
            if v.is_finite() && v >= lo && v <= hi {
                Ok(())
            } else {
                Err(format!(
                    "echo `{name}` is {}; it must be in [{lo}, {hi}]",
                    crate::error::shown_number(v)
                ))
            }
        };
        check("mhz", self.frequency_mhz, 1.0, 20.0)?;
        check("gain", self.gain_db, -20.0, 90.0)?;
        check("speckle", self.speckle, 0.0, 1.0)?;
        if let Some(t) = self.tail_db {
            check("tail", t, -60.0, 0.0)?;
        }
        check("tail_decay", self.tail_decay_db, 0.0, 20.0)?;
        check("background", self.background, 0.0, 2.0)?;
        check("tgc", self.tgc_db_per_cm, -10.0, 10.0)?;
        check("dr", self.dynamic_range_db, 20.0, 100.0)?;
        check("acceptance", self.acceptance_rad, 0.02, 1.5)
    }
}
