//! Progress of a training run, shared by the trainers: a progress bar over the run's steps on a
//! terminal, and the per-epoch log lines, which go through `tracing` with the bar held aside.

use std::io::IsTerminal;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// Whether a progress bar is drawn by default: when stderr is a terminal.
pub fn on_terminal() -> bool {
    std::io::stderr().is_terminal()
}

/// The progress bar of one run (hidden when not shown).
#[derive(Debug)]
pub struct Progress {
    bar: Option<ProgressBar>,
}

impl Progress {
    /// A bar over `total_steps` steps; `show` `None` draws it when stderr is a terminal. No bar
    /// is drawn for a run with nothing to do.
    pub fn new(total_steps: u64, show: Option<bool>) -> Self {
        let show = show.unwrap_or_else(on_terminal);
        if !show || total_steps == 0 {
            return Self { bar: None };
        }
        let bar = ProgressBar::with_draw_target(Some(total_steps), ProgressDrawTarget::stderr());
        let style = ProgressStyle::with_template(
            "{elapsed_precise} [{bar:30}] {pos}/{len} steps (eta {eta}) {msg}",
        )
        .map(|s| s.progress_chars("=> "))
        .unwrap_or_else(|_| ProgressStyle::default_bar());
        bar.set_style(style);
        Self { bar: Some(bar) }
    }

    /// Whether a bar is drawn.
    pub fn is_shown(&self) -> bool {
        self.bar.is_some()
    }

    /// One step done; `message` (e.g. the running loss) is built only when a bar is drawn.
    pub fn step(&self, message: impl FnOnce() -> String) {
        if let Some(bar) = &self.bar {
            bar.inc(1);
            bar.set_message(message());
        }
    }

    /// Runs `log` (a `tracing` event) with the bar cleared, then redraws it.
    pub fn log(&self, log: impl FnOnce()) {
        match &self.bar {
            Some(bar) => bar.suspend(log),
            None => log(),
        }
    }

    /// Removes the bar.
    pub fn finish(self) {
        if let Some(bar) = self.bar {
            bar.finish_and_clear();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_hidden_bar_builds_no_message_and_still_logs() {
        let p = Progress::new(10, Some(false));
        assert!(!p.is_shown());
        p.step(|| unreachable!("no message without a bar"));
        let mut logged = false;
        p.log(|| logged = true);
        assert!(logged);
        assert!(!Progress::new(0, Some(true)).is_shown());
        let shown = Progress::new(3, Some(true));
        assert!(shown.is_shown());
        shown.step(|| "step 1".into());
        shown.finish();
    }
}
