//! One stream's order, kept against wild values: timestamps, frame indices and sample
//! numbers must not go back, and one value far ahead of the rest (a timestamp of
//! 4294967295.5 s, a frame index of 2³²−1) must cost that one value, not every value
//! after it. Plain values: used by the engine, `serve` and `igtl-acquire`.
//!
//! The rule ([`Order::check`]): a value before the last one taken is refused; a value
//! that leaps further ahead than the stream's limit allows — and the first value of a
//! stream, which nothing vouches for — is held until the next value says what it was:
//! the next at or after it confirms it (a real gap: both are taken, in order); the next
//! between the last value taken and it shows it was wild (it is dropped, the next is
//! judged as if it had never come). A real leap thus costs one value's latency, a wild
//! one costs itself only.

/// A value a stream's order is kept on.
pub trait Stamp: Copy + std::fmt::Debug {
    /// Whether `self` may come after `prev`.
    fn after(&self, prev: &Self) -> bool;
    /// Whether `self` is further ahead of `prev` than `limit` allows.
    fn leaps(&self, prev: &Self, limit: &Self) -> bool;
}

/// A time in seconds: equal times may follow each other.
impl Stamp for f64 {
    fn after(&self, prev: &Self) -> bool {
        *self >= *prev
    }
    fn leaps(&self, prev: &Self, limit: &Self) -> bool {
        *self - *prev > *limit
    }
}

/// A running number (a publisher's sample number): each must be above the last.
impl Stamp for u64 {
    fn after(&self, prev: &Self) -> bool {
        *self > *prev
    }
    fn leaps(&self, prev: &Self, limit: &Self) -> bool {
        *self - *prev > *limit
    }
}

/// A frame: its index (above the last) and its timestamp (not before the last). Its
/// limit is a number of frames and a time per frame: a frame leaps when its index is
/// more than `limit.index` ahead, or its time more than `limit.t` seconds per index step
/// (plus one step) ahead.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameStamp {
    pub index: u32,
    pub t: f64,
}

impl Stamp for FrameStamp {
    fn after(&self, prev: &Self) -> bool {
        self.index > prev.index && self.t >= prev.t
    }
    fn leaps(&self, prev: &Self, limit: &Self) -> bool {
        let steps = self.index - prev.index;
        steps > limit.index || self.t - prev.t > limit.t * (steps as f64 + 1.0)
    }
}

/// What [`Order::check`] decided about a value.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Verdict<K> {
    /// In order: use it now.
    Take,
    /// Held: the next value says whether it is used (see the module docs).
    Hold,
    /// Before the last value taken: refused (`last` is that value).
    Back { last: K },
}

/// What became of the value held before this one, if any.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Settled<K> {
    /// This value came at or after it: use it now, before this one.
    Confirmed(K),
    /// This value came between the last value taken and it: it was wild, drop it.
    Wild(K),
}

/// See [`Order::check`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Checked<K> {
    pub settled: Option<Settled<K>>,
    pub verdict: Verdict<K>,
}

/// One stream's order (see the module docs).
#[derive(Debug, Clone)]
pub struct Order<K> {
    last: Option<K>,
    held: Option<K>,
    limit: K,
}

impl<K: Stamp> Order<K> {
    /// A stream whose values may leap ahead by at most `limit` without being held.
    pub fn new(limit: K) -> Self {
        Order {
            last: None,
            held: None,
            limit,
        }
    }

    /// The last value taken.
    pub fn last(&self) -> Option<K> {
        self.last
    }

    /// The value held, if any.
    pub fn held(&self) -> Option<K> {
        self.held
    }

    /// Judges the next value of the stream: what becomes of the value held before it
    /// (if any), and of this one.
    pub fn check(&mut self, k: K) -> Checked<K> {
        let mut settled = None;
        if let Some(h) = self.held {
            if k.after(&h) {
                self.last = Some(h);
                self.held = None;
                settled = Some(Settled::Confirmed(h));
            } else if self.last.is_none_or(|l| k.after(&l)) {
                self.held = None;
                settled = Some(Settled::Wild(h));
            } else if let Some(last) = self.last {
                return Checked {
                    settled: None,
                    verdict: Verdict::Back { last },
                };
            }
        }
        let verdict = match self.last {
            None => {
                self.held = Some(k);
                Verdict::Hold
            }
            Some(last) if !k.after(&last) => Verdict::Back { last },
            Some(last) if k.leaps(&last, &self.limit) => {
                self.held = Some(k);
                Verdict::Hold
            }
            Some(_) => {
                self.last = Some(k);
                Verdict::Take
            }
        };
        Checked { settled, verdict }
    }

    /// At the end of a stream: the value held, now taken (nothing came to refute it).
    pub fn release(&mut self) -> Option<K> {
        let h = self.held.take()?;
        self.last = Some(h);
        Some(h)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(order: &mut Order<f64>, values: &[f64]) -> (Vec<f64>, Vec<f64>) {
        let (mut taken, mut dropped) = (Vec::new(), Vec::new());
        for &v in values {
            let c = order.check(v);
            match c.settled {
                Some(Settled::Confirmed(h)) => taken.push(h),
                Some(Settled::Wild(h)) => dropped.push(h),
                None => {}
            }
            match c.verdict {
                Verdict::Take => taken.push(v),
                Verdict::Back { .. } => dropped.push(v),
                Verdict::Hold => {}
            }
        }
        (taken, dropped)
    }

    #[test]
    fn one_wild_value_costs_itself() {
        let mut o = Order::new(0.1);
        let (taken, dropped) = run(&mut o, &[1.0, 1.02, 4294967295.5, 1.04, 1.06, 1.08]);
        assert_eq!(taken, [1.0, 1.02, 1.04, 1.06, 1.08]);
        assert_eq!(dropped, [4294967295.5]);
    }

    #[test]
    fn a_wild_first_value_costs_itself() {
        let mut o = Order::new(0.1);
        let (taken, dropped) = run(&mut o, &[1e18, 1.0, 1.02]);
        assert_eq!(taken, [1.0, 1.02]);
        assert_eq!(dropped, [1e18]);
    }

    #[test]
    fn a_real_gap_is_taken_one_value_late() {
        let mut o = Order::new(0.1);
        let (taken, dropped) = run(&mut o, &[1.0, 1.02, 5.0, 5.02]);
        assert_eq!(taken, [1.0, 1.02, 5.0, 5.02]);
        assert!(dropped.is_empty());
        // A leap held at the end is released.
        let (taken, _) = run(&mut o, &[9.0]);
        assert!(taken.is_empty());
        assert_eq!(o.release(), Some(9.0));
    }

    #[test]
    fn backwards_values_are_refused_and_keep_the_held_one() {
        let mut o = Order::new(0.1);
        let (taken, dropped) = run(&mut o, &[1.0, 1.02, 7.0, 0.5, 7.01]);
        assert_eq!(taken, [1.0, 1.02, 7.0, 7.01]);
        assert_eq!(dropped, [0.5]);
    }

    #[test]
    fn frames_leap_by_index_or_by_time() {
        let limit = FrameStamp { index: 90, t: 0.05 };
        let f = |index, t| FrameStamp { index, t };
        assert!(!f(1, 0.033).leaps(&f(0, 0.0), &limit));
        assert!(f(u32::MAX, 0.066).leaps(&f(0, 0.0), &limit));
        assert!(f(1, 4294967295.5).leaps(&f(0, 0.0), &limit));
        // Ten dropped frames: ten periods on, not a leap.
        assert!(!f(11, 0.366).leaps(&f(0, 0.0), &limit));
        assert!(!f(2, 0.066).after(&f(2, 0.033)));
        assert!(!f(3, 0.01).after(&f(2, 0.033)));
    }
}
