//! Progress of long jobs: an indicatif spinner line on a terminal, plain lines otherwise
//! (CI logs, redirected output). Every message also goes to the tracing log.

use indicatif::{ProgressBar, ProgressStyle};
use std::io::IsTerminal;

/// A progress reporter.
pub struct Progress {
    bar: Option<ProgressBar>,
}

impl Progress {
    /// A reporter for `total` steps (0 if unknown).
    pub fn new(total: u64) -> Self {
        let bar = std::io::stderr().is_terminal().then(|| {
            let b = if total > 0 {
                ProgressBar::new(total)
            } else {
                ProgressBar::new_spinner()
            };
            b.set_style(
                ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} {msg}")
                    .unwrap_or_else(|_| ProgressStyle::default_bar())
                    .progress_chars("=> "),
            );
            b
        });
        Self { bar }
    }

    /// One step done, with a status message.
    pub fn tick(&self, msg: &str) {
        tracing::info!("{msg}");
        match &self.bar {
            Some(b) => {
                b.inc(1);
                b.set_message(msg.to_string());
            }
            None => eprintln!("{msg}"),
        }
    }

    /// A message that stays (not a step).
    pub fn println(&self, msg: &str) {
        tracing::info!("{msg}");
        match &self.bar {
            Some(b) => b.println(msg),
            None => eprintln!("{msg}"),
        }
    }

    /// Ends the bar.
    pub fn finish(&self) {
        if let Some(b) = &self.bar {
            b.finish_and_clear();
        }
    }
}
