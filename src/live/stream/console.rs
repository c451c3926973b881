//! What the live processes print, without ever waiting on the terminal: lines go to a
//! writer thread through a bounded queue, so a stderr that nobody reads (a full pipe)
//! stalls that thread, never the engine; what does not fit in the queue is counted and
//! said when it can be. Repeated messages of one kind (a rejected frame, a dropped
//! message) are said at most [`PER_SECOND`] times a second, then as a count.
//!
//! Plain values and a thread: used by `serve`, `demo --live` and `igtl-acquire`.

use std::collections::BTreeMap;
use std::io::Write;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Lines waiting for the writer: beyond, a line is counted and not printed.
pub const QUEUE: usize = 1024;
/// Lines of one kind said per second; the rest of that second is one count.
pub const PER_SECOND: u32 = 5;

enum Msg {
    /// Said as it is.
    Line(String),
    /// One of a kind (rate-limited per prefix and kind).
    Event(&'static str, &'static str, String),
    /// Print what is counted and finish.
    End,
}

/// Where the lines are written (stderr, or a test's buffer).
pub type Sink = Box<dyn Write + Send>;

/// The non-blocking console (see the module docs); clones say through the same writer.
#[derive(Clone)]
pub struct Console {
    tx: SyncSender<Msg>,
    lost: Arc<AtomicU64>,
    writer: Arc<Mutex<Option<JoinHandle<()>>>>,
}

impl std::fmt::Debug for Console {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Console")
            .field("lost", &self.lost.load(Ordering::Relaxed))
            .finish_non_exhaustive()
    }
}

impl Console {
    /// A console writing to stderr.
    pub fn stderr() -> Self {
        Self::to(Box::new(std::io::stderr()))
    }

    /// A console writing to `sink`.
    pub fn to(sink: Sink) -> Self {
        let (tx, rx) = sync_channel(QUEUE);
        let lost = Arc::new(AtomicU64::new(0));
        let writer = {
            std::thread::Builder::new()
                .name("console".into())
                .spawn(move || write_lines(rx, sink))
                .ok()
        };
        Console {
            tx,
            lost,
            writer: Arc::new(Mutex::new(writer)),
        }
    }

    fn send(&self, m: Msg) {
        match self.tx.try_send(m) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) | Err(TrySendError::Disconnected(_)) => {
                self.lost.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    /// A line said as it is (a cycle's result, a summary).
    pub fn line(&self, text: impl Into<String>) {
        self.send(Msg::Line(text.into()));
    }

    /// One of a repeated kind of message (`kind` prefixes it): said at most
    /// [`PER_SECOND`] times a second, the rest as a count.
    pub fn event(&self, kind: &'static str, text: impl Into<String>) {
        self.send(Msg::Event(kind, "", text.into()));
    }

    /// [`Self::event`] limited per `kind` under a common `prefix` (`rejected: …` of each
    /// reason counted on its own: one flood hides no other reason).
    pub fn event_of(&self, prefix: &'static str, kind: &'static str, text: impl Into<String>) {
        self.send(Msg::Event(prefix, kind, text.into()));
    }

    /// Lines that could not be queued (the writer was behind).
    pub fn lost(&self) -> u64 {
        self.lost.load(Ordering::Relaxed)
    }

    /// Says what is counted and waits up to `within` for the writer to finish; a writer
    /// stuck on a terminal nobody reads is left behind (the process ends without it).
    pub fn finish(&self, within: Duration) {
        let lost = self.lost();
        if lost > 0 {
            let _ = self.tx.try_send(Msg::Line(format!(
                "({lost} lines not printed: the terminal was not read fast enough)"
            )));
        }
        let until = Instant::now() + within;
        // The end marker must get in: wait for room, up to the deadline.
        let mut end = Msg::End;
        loop {
            match self.tx.try_send(end) {
                Ok(()) => break,
                Err(TrySendError::Full(m)) if Instant::now() < until => {
                    end = m;
                    std::thread::sleep(Duration::from_millis(5));
                }
                Err(_) => return,
            }
        }
        let writer = self.writer.lock().ok().and_then(|mut w| w.take());
        if let Some(w) = writer {
            while !w.is_finished() && Instant::now() < until {
                std::thread::sleep(Duration::from_millis(5));
            }
            if w.is_finished() {
                let _ = w.join();
            }
        }
    }
}

/// Per kind: lines said in the current second and how many were not.
#[derive(Default)]
struct Window {
    said: u32,
    held_back: u64,
}

fn write_lines(rx: Receiver<Msg>, mut sink: Sink) {
    let mut windows: BTreeMap<(&'static str, &'static str), Window> = BTreeMap::new();
    let mut started = Instant::now();
    let say = |sink: &mut Sink, text: &str| {
        let _ = writeln!(sink, "{text}");
    };
    let flush_counts =
        |sink: &mut Sink, windows: &mut BTreeMap<(&'static str, &'static str), Window>| {
            for ((prefix, kind), w) in windows.iter_mut() {
                if w.held_back > 0 {
                    let of = if kind.is_empty() {
                        String::new()
                    } else {
                        format!(" ({kind})")
                    };
                    let _ = writeln!(
                        sink,
                        "{prefix}{of}: {} more in the last second (not shown)",
                        w.held_back
                    );
                }
                *w = Window::default();
            }
        };
    loop {
        let m = match rx.recv_timeout(Duration::from_millis(250)) {
            Ok(m) => Some(m),
            Err(RecvTimeoutError::Timeout) => None,
            Err(RecvTimeoutError::Disconnected) => Some(Msg::End),
        };
        if started.elapsed() >= Duration::from_secs(1) {
            flush_counts(&mut sink, &mut windows);
            started = Instant::now();
        }
        match m {
            None => {}
            Some(Msg::Line(text)) => say(&mut sink, &text),
            Some(Msg::Event(prefix, kind, text)) => {
                let w = windows.entry((prefix, kind)).or_default();
                if w.said < PER_SECOND {
                    w.said += 1;
                    say(&mut sink, &format!("{prefix}: {text}"));
                } else {
                    w.held_back += 1;
                }
            }
            Some(Msg::End) => {
                flush_counts(&mut sink, &mut windows);
                let _ = sink.flush();
                return;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Clone, Default)]
    struct Shared(Arc<Mutex<Vec<u8>>>);
    impl Write for Shared {
        fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
            self.0
                .lock()
                .map_err(|_| std::io::Error::other("lock"))?
                .extend_from_slice(b);
            Ok(b.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    #[test]
    fn repeated_messages_become_a_count() {
        let buf = Shared::default();
        let c = Console::to(Box::new(buf.clone()));
        c.line("first");
        for k in 0..500 {
            c.event("rejected", format!("frame {k}"));
        }
        c.finish(Duration::from_secs(5));
        let text = String::from_utf8(buf.0.lock().map(|b| b.clone()).unwrap_or_default())
            .unwrap_or_default();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines[0], "first");
        let said = lines
            .iter()
            .filter(|l| l.starts_with("rejected: frame"))
            .count();
        assert_eq!(said, PER_SECOND as usize, "{text}");
        assert!(
            text.contains(&format!("rejected: {} more", 500 - PER_SECOND)),
            "{text}"
        );
    }

    /// A sink that never takes a byte (a pipe nobody reads).
    struct Stuck;
    impl Write for Stuck {
        fn write(&mut self, _: &[u8]) -> std::io::Result<usize> {
            std::thread::sleep(Duration::from_secs(3600));
            Ok(0)
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    #[test]
    fn a_stuck_terminal_never_blocks_the_caller() {
        let c = Console::to(Box::new(Stuck));
        let t = Instant::now();
        for k in 0..100_000 {
            c.line(format!("line {k}"));
        }
        assert!(c.lost() > 0);
        c.finish(Duration::from_millis(200));
        assert!(t.elapsed() < Duration::from_secs(30));
    }
}
