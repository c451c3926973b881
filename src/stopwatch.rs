//! The pipeline's stage clock: each stage of a calibration wrapped in [`stage`] has its
//! wall time recorded while [`timed`] runs on the same thread (`sonocal bench`'s rows,
//! `calibrate --timings`), and costs one thread-local check otherwise. Uses nothing else
//! of the crate.

use std::cell::RefCell;
use std::time::{Duration, Instant};

thread_local! {
    static SINK: RefCell<Option<Vec<(&'static str, Duration)>>> = const { RefCell::new(None) };
}

/// Runs `f`, recording its wall time under `name` when a [`timed`] on this thread is
/// listening (a stage run twice is recorded twice).
pub fn stage<R>(name: &'static str, f: impl FnOnce() -> R) -> R {
    if SINK.with(|s| s.borrow().is_none()) {
        return f();
    }
    let start = Instant::now();
    let r = f();
    let took = start.elapsed();
    SINK.with(|s| {
        if let Some(v) = s.borrow_mut().as_mut() {
            v.push((name, took));
        }
    });
    r
}

/// Runs `f` and returns what it gave with the stages it ran, in the order they ended
/// (an enclosing [`timed`] gets them too).
pub fn timed<R>(f: impl FnOnce() -> R) -> (R, Vec<(&'static str, Duration)>) {
    let outer = SINK.with(|s| s.replace(Some(Vec::new())));
    let r = f();
    let mine = SINK.with(|s| s.replace(outer)).unwrap_or_default();
    SINK.with(|s| {
        if let Some(v) = s.borrow_mut().as_mut() {
            v.extend(mine.iter().copied());
        }
    });
    (r, mine)
}

/// The stages' times summed by name, in the order each name first ended, ms.
pub fn totals(stages: &[(&'static str, Duration)]) -> Vec<(&'static str, f64)> {
    let mut out: Vec<(&'static str, f64)> = Vec::new();
    for &(name, d) in stages {
        let ms = d.as_secs_f64() * 1e3;
        match out.iter_mut().find(|(n, _)| *n == name) {
            Some(e) => e.1 += ms,
            None => out.push((name, ms)),
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stages_are_recorded_only_while_timed() {
        assert_eq!(stage("alone", || 1), 1);
        let (r, got) = timed(|| {
            stage("a", || std::thread::sleep(Duration::from_millis(2)));
            let (_, inner) = timed(|| stage("b", || ()));
            assert_eq!(inner.len(), 1);
            stage("a", || 7)
        });
        assert_eq!(r, 7);
        let names: Vec<&str> = got.iter().map(|s| s.0).collect();
        assert_eq!(names, ["a", "b", "a"]);
        let t = totals(&got);
        assert_eq!(t.len(), 2);
        assert!(t[0].1 >= 2.0, "{t:?}");
        assert_eq!(timed(|| ()).1.len(), 0);
    }
}
