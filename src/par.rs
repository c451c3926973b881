//! The one way the CPU path uses both cores: a map over a slice on rayon's pool (one
//! thread per core, started once; items split and stolen as threads come free), results
//! in input order. A pool, not threads started per map: starting a thread cost about
//! 100 µs on the 2-vCPU VMs sonocal is measured on, and a calibration's estimation makes
//! about 80 maps.

use std::cell::Cell;

thread_local! {
    static SERIAL: Cell<bool> = const { Cell::new(false) };
}

/// Runs `f` with every [`map`] it makes on this thread kept on this thread: background
/// work (the live engine's estimation) that must not take the core the per-frame path
/// runs on.
pub fn serial<R>(f: impl FnOnce() -> R) -> R {
    let was = SERIAL.with(|s| s.replace(true));
    let r = f();
    SERIAL.with(|s| s.set(was));
    r
}

/// `items.iter().map(f)`, on all cores (on this thread alone inside [`serial`]).
pub fn map<T: Sync, R: Send>(items: &[T], f: impl Fn(&T) -> R + Sync) -> Vec<R> {
    if SERIAL.with(Cell::get) {
        return items.iter().map(f).collect();
    }
    use rayon::prelude::*;
    // A panic in `f` is a bug, not input: rayon carries it to the caller.
    let f = &f;
    items.par_iter().map(f).collect()
}

/// [`map`] for fallible work: the first error (in input order) wins.
pub fn try_map<T: Sync, R: Send, E: Send>(
    items: &[T],
    f: impl Fn(&T) -> Result<R, E> + Sync,
) -> Result<Vec<R>, E> {
    map(items, f).into_iter().collect()
}

#[cfg(test)]
mod tests {
    #[test]
    fn keeps_order_and_first_error() {
        let v: Vec<u32> = (0..1000).collect();
        assert_eq!(
            super::map(&v, |x| x * 2),
            v.iter().map(|x| x * 2).collect::<Vec<_>>()
        );
        let r = super::try_map(&v, |&x| if x % 300 == 299 { Err(x) } else { Ok(x) });
        assert_eq!(r, Err(299));
        assert!(super::map(&Vec::<u32>::new(), |x| *x).is_empty());
        let me = std::thread::current().id();
        let ids = super::serial(|| super::map(&v, |_| std::thread::current().id()));
        assert!(ids.iter().all(|&id| id == me));
    }
}
