//! Progress of a long stage: an `indicatif` bar on a terminal, or, with
//! `--no-progress` or when stderr is not a terminal (logs, `nohup`, CI), one
//! plain line at every tenth of the stage, so that a stage of an hour (the
//! latent cache of a 4,200-episode split) is not an hour of silence in the
//! log.

use std::io::Write;
use std::time::{Duration, Instant};

/// How many plain lines a stage writes at most (one per tenth).
pub const LINES_PER_STAGE: u64 = 10;

pub struct StageProgress {
    inner: Inner,
}

enum Inner {
    Bar(indicatif::ProgressBar),
    Lines(Lines),
}

struct Lines {
    prefix: String,
    len: u64,
    /// The next position (in tenths of the stage) that gets a line.
    next_tenth: u64,
    message: String,
    started: Instant,
    out: Box<dyn Write + Send>,
}

impl StageProgress {
    /// A bar when `bar` is true and stderr is a terminal, plain lines on
    /// stderr otherwise (a bar into a log file is drawn nowhere, and the
    /// log would stay empty for the whole stage).
    pub fn new(bar: bool, len: u64, prefix: &str) -> Self {
        use std::io::IsTerminal;
        if bar && std::io::stderr().is_terminal() {
            let b = indicatif::ProgressBar::new(len);
            let style = indicatif::ProgressStyle::with_template("{prefix} [{elapsed_precise}] {wide_bar} {pos}/{len} (eta {eta}) {msg}")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar());
            b.set_style(style);
            b.set_prefix(prefix.to_string());
            return StageProgress { inner: Inner::Bar(b) };
        }
        Self::lines(len, prefix, Box::new(std::io::stderr()))
    }

    /// Plain lines into `out` (tests pass a buffer).
    pub fn lines(len: u64, prefix: &str, out: Box<dyn Write + Send>) -> Self {
        StageProgress {
            inner: Inner::Lines(Lines { prefix: prefix.to_string(), len, next_tenth: 1, message: String::new(), started: Instant::now(), out }),
        }
    }

    /// Where the stage stands. In line mode a position that crosses one or
    /// more tenths writes one line; a resumed stage (starting past some
    /// tenths) does not report the tenths it skipped.
    pub fn set_position(&mut self, pos: u64) {
        match &mut self.inner {
            Inner::Bar(b) => b.set_position(pos),
            Inner::Lines(l) => l.advance(pos),
        }
    }

    /// Start position of a resumed stage: no line for the part already done.
    pub fn start_at(&mut self, pos: u64) {
        match &mut self.inner {
            Inner::Bar(b) => b.set_position(pos),
            Inner::Lines(l) => l.next_tenth = l.tenth_of(pos) + 1,
        }
    }

    /// The text after the counts (loss, learning rate, ...).
    pub fn set_message(&mut self, msg: String) {
        match &mut self.inner {
            Inner::Bar(b) => b.set_message(msg),
            Inner::Lines(l) => l.message = msg,
        }
    }

    /// The stage is done: the bar disappears (the stage prints its own summary).
    pub fn finish(self) {
        if let Inner::Bar(b) = self.inner {
            b.finish_and_clear();
        }
    }

    /// The stage stopped early on purpose (`--halt-after-step`): the bar stays.
    pub fn abandon(self) {
        if let Inner::Bar(b) = self.inner {
            b.abandon();
        }
    }
}

impl Lines {
    fn tenth_of(&self, pos: u64) -> u64 {
        if self.len == 0 {
            return LINES_PER_STAGE;
        }
        (pos.min(self.len) * LINES_PER_STAGE) / self.len
    }

    fn advance(&mut self, pos: u64) {
        let tenth = self.tenth_of(pos);
        if tenth < self.next_tenth {
            return;
        }
        self.next_tenth = tenth + 1;
        let elapsed = self.started.elapsed();
        let pct = if self.len == 0 { 100 } else { pos.min(self.len) * 100 / self.len };
        let sep = if self.message.is_empty() { "" } else { ", " };
        // A log line that cannot be written is not worth failing a run for.
        let _ = writeln!(self.out, "{}: {pos}/{} ({pct} %) after {}{sep}{}", self.prefix, self.len, clock(elapsed), self.message);
    }
}

/// `1 h 02 min`, `3 min 05 s`, `12 s`.
fn clock(d: Duration) -> String {
    let s = d.as_secs();
    match (s / 3600, (s % 3600) / 60, s % 60) {
        (0, 0, sec) => format!("{sec} s"),
        (0, min, sec) => format!("{min} min {sec:02} s"),
        (h, min, _) => format!("{h} h {min:02} min"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::{Arc, Mutex};

    #[derive(Clone, Default)]
    struct Sink(Arc<Mutex<Vec<u8>>>);
    impl Write for Sink {
        fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
            self.0.lock().unwrap().extend_from_slice(b);
            Ok(b.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }
    impl Sink {
        fn lines(&self) -> Vec<String> {
            String::from_utf8(self.0.lock().unwrap().clone()).unwrap().lines().map(str::to_string).collect()
        }
    }

    #[test]
    fn line_mode_writes_one_line_per_tenth_with_the_message() {
        let sink = Sink::default();
        let mut p = StageProgress::lines(1000, "[c] encoding train frames", Box::new(sink.clone()));
        for pos in (16..=1000).step_by(16).chain([1000]) {
            if pos == 512 {
                p.set_message("loss 0.5".into());
            }
            p.set_position(pos);
        }
        p.finish();
        let lines = sink.lines();
        assert_eq!(lines.len(), 10, "{lines:?}");
        assert!(lines[0].starts_with("[c] encoding train frames: 112/1000 (11 %) after "), "{}", lines[0]);
        assert!(lines[4].ends_with(", loss 0.5"), "{}", lines[4]);
        assert!(lines[9].starts_with("[c] encoding train frames: 1000/1000 (100 %)"), "{}", lines[9]);
    }

    #[test]
    fn a_jump_over_several_tenths_writes_one_line_and_a_resumed_stage_skips_what_was_done() {
        let sink = Sink::default();
        let mut p = StageProgress::lines(100, "[d] train", Box::new(sink.clone()));
        p.start_at(45);
        p.set_position(46);
        p.set_position(49);
        p.set_position(80);
        p.set_position(100);
        let lines = sink.lines();
        assert_eq!(lines.len(), 2, "{lines:?}");
        assert!(lines[0].starts_with("[d] train: 80/100 (80 %)"), "{}", lines[0]);
        assert!(lines[1].starts_with("[d] train: 100/100 (100 %)"), "{}", lines[1]);
    }

    #[test]
    fn clock_reads_like_a_person_writes_it() {
        assert_eq!(clock(Duration::from_secs(12)), "12 s");
        assert_eq!(clock(Duration::from_secs(185)), "3 min 05 s");
        assert_eq!(clock(Duration::from_secs(3720)), "1 h 02 min");
    }
}
