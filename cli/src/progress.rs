//! Progress of long stages, for terminals and for logs.
//!
//! On a terminal a [`Progress`] is an `indicatif` bar. When stderr is not a terminal (CI, a
//! pipe, a container log) a bar would print nothing until it is cleared, so it writes plain
//! lines instead: one when the stage starts, one at least every [`LINE_PERIOD`] while it runs
//! (from a timer thread, so a stage whose callbacks are far apart still shows it is alive),
//! and one when it ends, each with position, length, rate, ETA and the last message.

use std::io::IsTerminal;
use std::sync::mpsc::{self, RecvTimeoutError, Sender};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressStyle};

/// Longest interval between two progress lines when stderr is not a terminal.
pub const LINE_PERIOD: Duration = Duration::from_secs(10);

/// What the line writer knows about the stage.
#[derive(Debug)]
struct State {
    what: String,
    len: u64,
    pos: u64,
    msg: String,
    start: Instant,
}

impl State {
    fn line(&self, tag: &str) -> String {
        let secs = self.start.elapsed().as_secs_f64();
        let rate = if secs > 0.0 { self.pos as f64 / secs } else { 0.0 };
        let eta = if rate > 0.0 && self.len > self.pos {
            format!(", ETA {:.0} s", (self.len - self.pos) as f64 / rate)
        } else {
            String::new()
        };
        let pct = if self.len > 0 { 100.0 * self.pos as f64 / self.len as f64 } else { 0.0 };
        let msg = if self.msg.is_empty() { String::new() } else { format!(" {}", self.msg) };
        format!(
            "[progress] {} {tag}: {}/{} ({pct:.0} %) after {secs:.0} s, {rate:.1}/s{eta}{msg}",
            self.what, self.pos, self.len
        )
    }
}

/// Where the progress goes.
enum Sink {
    Bar(ProgressBar),
    Lines { state: Arc<Mutex<State>>, stop: Option<Sender<()>>, timer: Option<JoinHandle<()>> },
    Hidden,
}

/// A stage's progress: a bar on a terminal, periodic lines otherwise (see the module docs).
pub struct Progress {
    sink: Sink,
}

impl Progress {
    /// A stage of `len` steps called `what`, shown as the terminal allows.
    pub fn new(len: u64, what: &str) -> Progress {
        if std::io::stderr().is_terminal() {
            Progress::bar(len, what)
        } else {
            Progress::lines(len, what)
        }
    }

    /// Nothing shown (e.g. under `--json`).
    pub fn hidden() -> Progress {
        Progress { sink: Sink::Hidden }
    }

    /// An `indicatif` bar.
    pub fn bar(len: u64, what: &str) -> Progress {
        let pb = ProgressBar::new(len);
        pb.set_style(
            ProgressStyle::with_template(&format!(
                "{what:>10} [{{bar:30}}] {{pos}}/{{len}} {{msg}} ({{per_sec}}, ETA {{eta}})"
            ))
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        Progress { sink: Sink::Bar(pb) }
    }

    /// Plain lines on stderr, every [`LINE_PERIOD`] at most apart.
    pub fn lines(len: u64, what: &str) -> Progress {
        Progress::lines_every(len, what, LINE_PERIOD)
    }

    fn lines_every(len: u64, what: &str, period: Duration) -> Progress {
        let state = Arc::new(Mutex::new(State {
            what: what.to_string(),
            len,
            pos: 0,
            msg: String::new(),
            start: Instant::now(),
        }));
        if let Ok(s) = state.lock() {
            eprintln!("{}", s.line("started"));
        }
        let (stop, stopped) = mpsc::channel::<()>();
        let shared = Arc::clone(&state);
        let timer = std::thread::Builder::new()
            .name("progress".into())
            .spawn(move || {
                while let Err(RecvTimeoutError::Timeout) = stopped.recv_timeout(period) {
                    if let Ok(s) = shared.lock() {
                        eprintln!("{}", s.line("running"));
                    }
                }
            })
            .ok();
        Progress { sink: Sink::Lines { state, stop: Some(stop), timer } }
    }

    fn with_state(&self, f: impl FnOnce(&mut State)) {
        if let Sink::Lines { state, .. } = &self.sink
            && let Ok(mut s) = state.lock()
        {
            f(&mut s);
        }
    }

    /// Sets the position.
    pub fn set_position(&self, pos: u64) {
        match &self.sink {
            Sink::Bar(pb) => pb.set_position(pos),
            _ => self.with_state(|s| s.pos = pos),
        }
    }

    /// Advances the position by `n`.
    pub fn inc(&self, n: u64) {
        match &self.sink {
            Sink::Bar(pb) => pb.inc(n),
            _ => self.with_state(|s| s.pos += n),
        }
    }

    /// Sets the message shown after the counts.
    pub fn set_message(&self, msg: impl Into<String>) {
        let msg = msg.into();
        match &self.sink {
            Sink::Bar(pb) => pb.set_message(msg),
            _ => self.with_state(|s| s.msg = msg),
        }
    }

    /// Ends the stage: clears the bar, or writes the last line.
    pub fn finish(mut self) {
        self.end();
    }

    fn end(&mut self) {
        match &mut self.sink {
            Sink::Bar(pb) => pb.finish_and_clear(),
            Sink::Lines { state, stop, timer } => {
                // Dropping the sender wakes the timer thread, which then returns.
                drop(stop.take());
                if let Some(t) = timer.take() {
                    let _ = t.join();
                    if let Ok(s) = state.lock() {
                        eprintln!("{}", s.line("done"));
                    }
                }
            }
            Sink::Hidden => {}
        }
    }
}

impl Drop for Progress {
    fn drop(&mut self) {
        self.end();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_report_position_rate_and_message() {
        let s = State {
            what: "imitation".into(),
            len: 10,
            pos: 4,
            msg: "loss 0.5".into(),
            start: Instant::now() - Duration::from_secs(2),
        };
        let line = s.line("running");
        assert!(line.starts_with("[progress] imitation running: 4/10 (40 %) after 2 s"), "{line}");
        assert!(
            line.contains("2.0/s") && line.contains("ETA 3 s") && line.ends_with("loss 0.5"),
            "{line}"
        );
    }

    #[test]
    fn the_timer_thread_stops_when_the_stage_ends() {
        let p = Progress::lines_every(3, "test", Duration::from_millis(5));
        p.inc(2);
        std::thread::sleep(Duration::from_millis(30));
        let Sink::Lines { state, .. } = &p.sink else { panic!("lines expected") };
        let state = Arc::clone(state);
        p.finish();
        assert_eq!(state.lock().unwrap().pos, 2);
        // The only other owner was the timer thread, joined by finish.
        assert_eq!(Arc::strong_count(&state), 1);
    }
}
