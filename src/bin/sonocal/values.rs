//! Value parsers for the command line's numbers: every float option is range-checked
//! when the line is parsed, so a bad value is a usage error (exit 2) naming the option's
//! value, never a panic or an error after the work.

use sonocal::error::shown;
use sonocal::live::stream::Rate;

fn number(s: &str) -> Result<f64, String> {
    let v: f64 = s
        .trim()
        .parse()
        .map_err(|_| format!("{} is not a number", shown(s)))?;
    if v.is_finite() {
        Ok(v)
    } else {
        Err(format!("{} is not a finite number", shown(s)))
    }
}

fn within(s: &str, lo: f64, hi: f64, lo_open: bool, unit: &str) -> Result<f64, String> {
    let v = number(s)?;
    let above = if lo_open { v > lo } else { v >= lo };
    if above && v <= hi {
        Ok(v)
    } else {
        Err(format!(
            "{} is outside {}{lo}, {hi}] {unit}",
            shown(s),
            if lo_open { "(" } else { "[" }
        ))
    }
}

/// Seconds to wait, above 0 and at most a year.
pub fn seconds(s: &str) -> Result<f64, String> {
    within(s, 0.0, 365.0 * 86_400.0, true, "s")
}

/// A ball radius, mm: above 0, at most 10 (as dataset.json's `ball_radius_mm`).
pub fn radius_mm(s: &str) -> Result<f64, String> {
    within(s, 0.0, sonocal::recording::MAX_BALL_RADIUS_MM, true, "mm")
}

/// The robot's sweep, mm, 0 to 50.
pub fn sweep_mm(s: &str) -> Result<f64, String> {
    within(s, 0.0, 50.0, false, "mm")
}

/// The sweep's frequency, Hz, 0 to 50.
pub fn sweep_hz(s: &str) -> Result<f64, String> {
    within(s, 0.0, 50.0, false, "Hz")
}

/// Seconds (`0.04`, `0.04s`) or milliseconds (`40ms`).
fn seconds_or_ms(s: &str) -> Result<f64, String> {
    let t = s.trim();
    let (num, scale) = match t.strip_suffix("ms") {
        Some(n) => (n, 1e-3),
        None => (t.strip_suffix('s').unwrap_or(t), 1.0),
    };
    Ok(number(num)
        .map_err(|_| format!("{} is not seconds (0.04) or milliseconds (40ms)", shown(s)))?
        * scale)
}

/// A lag given as seconds (`0.04`, `0.04s`) or milliseconds (`40ms`), within ±1 s.
pub fn lag_s(s: &str) -> Result<f64, String> {
    let v = seconds_or_ms(s)?;
    if v.abs() <= 1.0 {
        Ok(v)
    } else {
        Err(format!("{} is outside [-1, 1] s", shown(s)))
    }
}

/// The lag's search range, seconds or milliseconds: above 1 ms, at most 5 s.
pub fn max_lag_s(s: &str) -> Result<f64, String> {
    let v = seconds_or_ms(s)?;
    let max = sonocal::temporal::align::MAX_LAG_LIMIT_S;
    if v > 1e-3 && v <= max {
        Ok(v)
    } else {
        Err(format!("{} is outside (0.001, {max}] s", shown(s)))
    }
}

/// A clip rectangle, `X,Y,WIDTH,HEIGHT` pixels (each side at least 2).
pub fn clip(s: &str) -> Result<sonocal::temporal::Clip, String> {
    let n: Vec<usize> = s
        .split(',')
        .map(|v| v.trim().parse::<usize>())
        .collect::<Result<_, _>>()
        .map_err(|_| format!("{} is not X,Y,WIDTH,HEIGHT (four whole numbers)", shown(s)))?;
    match n[..] {
        [x, y, width, height]
            if width >= 2 && height >= 2 && width <= 1 << 16 && height <= 1 << 16 =>
        {
            Ok(sonocal::temporal::Clip {
                x,
                y,
                width,
                height,
            })
        }
        _ => Err(format!(
            "{} is not X,Y,WIDTH,HEIGHT with both sides at least 2 pixels",
            shown(s)
        )),
    }
}

/// A count from 1 to 100 000 (runs, frames, features).
pub fn count(s: &str) -> Result<usize, String> {
    match s.trim().parse::<usize>() {
        Ok(n) if (1..=100_000).contains(&n) => Ok(n),
        Ok(n) => Err(format!("{n} is outside [1, 100000]")),
        Err(_) => Err(format!("{} is not a whole number", shown(s))),
    }
}

/// A server to connect to: `HOST:PORT` (`[V6]:PORT` for an IPv6 address), a host that is
/// not empty and a port from 1 to 65535. Whether the host resolves is found when
/// connecting (a name may come up later).
pub fn connect_addr(s: &str) -> Result<String, String> {
    let Some((host, port)) = s.rsplit_once(':') else {
        return Err(format!("{} is not HOST:PORT", shown(s)));
    };
    let host = host.trim_start_matches('[').trim_end_matches(']');
    if host.is_empty() || host.chars().any(char::is_whitespace) {
        return Err(format!("{}: no host before the port", shown(s)));
    }
    match port.parse::<u16>() {
        Ok(p) if p > 0 => Ok(s.to_string()),
        _ => Err(format!(
            "{}: the port must be a number from 1 to 65535",
            shown(s)
        )),
    }
}

/// Where to listen: `PORT` (127.0.0.1) or `HOST:PORT`, the port from 0 (any free one) to
/// 65535.
pub fn listen_addr(s: &str) -> Result<String, String> {
    if s.parse::<u16>().is_ok() {
        return Ok(s.to_string());
    }
    if s.chars().all(|c| c.is_ascii_digit()) && !s.is_empty() {
        return Err(format!("{}: a port is from 0 to 65535", shown(s)));
    }
    let Some((host, port)) = s.rsplit_once(':') else {
        return Err(format!("{} is not PORT or HOST:PORT", shown(s)));
    };
    if host.is_empty() {
        return Err(format!("{}: no host before the port", shown(s)));
    }
    match port.parse::<u16>() {
        Ok(_) => Ok(s.to_string()),
        Err(_) => Err(format!(
            "{}: the port must be a number from 0 to 65535",
            shown(s)
        )),
    }
}

/// An OpenIGTLink device name: at most 20 bytes of ASCII (the header's field).
pub fn device_name(s: &str) -> Result<String, String> {
    sonocal_igtl::Name::<20>::new(s)
        .map(|_| s.to_string())
        .map_err(|e| format!("{}: {e}", shown(s)))
}

/// `real` (the dataset's clock), `max`, or a speed-up factor from 0.001 to 10⁶.
pub fn rate(s: &str) -> Result<Rate, String> {
    match s {
        "real" => Ok(Rate::Real(1.0)),
        "max" => Ok(Rate::Max),
        x => within(x, 1e-3, 1e6, false, "")
            .map(Rate::Real)
            .map_err(|e| format!("expected real, max or a speed-up factor: {e}")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_hold_and_errors_are_short() {
        assert_eq!(seconds("1.5"), Ok(1.5));
        for bad in ["NaN", "inf", "-1", "0", "1e300", "x"] {
            assert!(seconds(bad).is_err(), "{bad}");
        }
        assert_eq!(lag_s("40ms"), Ok(0.04));
        assert_eq!(lag_s("-0.02"), Ok(-0.02));
        assert!(lag_s("2").is_err() && lag_s("NaNms").is_err());
        assert!(radius_mm("0").is_err() && radius_mm("10").is_ok() && radius_mm("10.01").is_err());
        assert_eq!(rate("max"), Ok(Rate::Max));
        assert!(rate("1e-300").is_err() && rate("4").is_ok());
        let long = "9".repeat(100_000);
        assert!(seconds(&long).unwrap_err().len() < 120);
        for bad in ["127.0.0.1:99999", "", "localhost", ":18944", "h:0", "h:x"] {
            assert!(connect_addr(bad).is_err(), "{bad}");
        }
        assert!(connect_addr("127.0.0.1:18944").is_ok() && connect_addr("[::1]:1").is_ok());
        for bad in ["70000", "", "h:70000", ":1"] {
            assert!(listen_addr(bad).is_err(), "{bad}");
        }
        assert!(listen_addr("0").is_ok() && listen_addr("0.0.0.0:18944").is_ok());
        assert!(device_name(&"x".repeat(21)).is_err() && device_name("Image_Reference").is_ok());
    }
}

#[cfg(test)]
mod help {
    /// Every argument of every command says what it is in `--help` (issue #11: `simulate
    /// OUT`, `--cycles`, `--seed`, `--json` … had no description).
    #[test]
    fn every_argument_is_described() {
        use clap::CommandFactory;
        let cli = crate::Cli::command();
        let mut missing = Vec::new();
        for sub in cli.get_subcommands() {
            for a in sub.get_arguments() {
                let id = a.get_id().as_str();
                if id == "help" || id == "version" {
                    continue;
                }
                if a.get_help().is_none() && a.get_long_help().is_none() {
                    missing.push(format!("{} {id}", sub.get_name()));
                }
            }
        }
        assert!(missing.is_empty(), "no help text: {missing:?}");
    }
}
