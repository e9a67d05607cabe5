//! Progress bars (indicatif, on stderr): steps with the running loss, the last validation
//! loss and the ETA for training; simulated time with the real-time factor for collection.
//! Each validation pass is also logged (tracing), so a run without a terminal leaves a record.

use std::time::Duration;

use controller::train::fit::{EvalPoint, Observer};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// A training progress bar.
#[derive(Debug)]
pub struct TrainBar {
    bar: ProgressBar,
    name: &'static str,
    ema: Option<f64>,
    val: f64,
}

impl TrainBar {
    /// A bar for `name` (`ssmp`, `baseline`) over `steps` steps; hidden when `quiet`.
    #[must_use]
    pub fn new(name: &'static str, steps: u64, quiet: bool) -> Self {
        let bar = ProgressBar::with_draw_target(
            Some(steps),
            if quiet {
                ProgressDrawTarget::hidden()
            } else {
                ProgressDrawTarget::stderr()
            },
        );
        bar.set_style(
            ProgressStyle::with_template(
                "{prefix:>8} [{elapsed_precise}] {bar:30} {pos}/{len} steps, {msg}, ETA {eta}",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        bar.set_prefix(name);
        bar.enable_steady_tick(Duration::from_millis(500));
        Self {
            bar,
            name,
            ema: None,
            val: f64::NAN,
        }
    }

    /// Removes the bar.
    pub fn finish(&self) {
        self.bar.finish_and_clear();
    }
}

impl Observer for TrainBar {
    fn step(&mut self, step: u64, _total: u64, loss: f32) {
        let l = f64::from(loss);
        let e = self.ema.map_or(l, |e| 0.98 * e + 0.02 * l);
        self.ema = Some(e);
        self.bar.set_position(step);
        if step.is_multiple_of(5) {
            self.bar
                .set_message(format!("loss {e:.3e}, val {:.3e}", self.val));
        }
    }

    fn eval(&mut self, p: &EvalPoint) {
        self.val = p.validation_loss;
        tracing::info!(
            model = self.name,
            step = p.step,
            train_loss = p.train_loss,
            validation_loss = p.validation_loss,
            best = p.improved,
            samples_per_s = p.samples_per_s.round(),
            "validation pass"
        );
    }
}

/// A collection progress bar in simulated seconds.
#[derive(Debug)]
pub struct CollectBar {
    bar: ProgressBar,
}

impl CollectBar {
    /// A bar over `duration_s` simulated seconds; hidden when `quiet`.
    #[must_use]
    pub fn new(duration_s: f64, quiet: bool) -> Self {
        let bar = ProgressBar::with_draw_target(
            Some(duration_s.ceil() as u64),
            if quiet {
                ProgressDrawTarget::hidden()
            } else {
                ProgressDrawTarget::stderr()
            },
        );
        bar.set_style(
            ProgressStyle::with_template(
                " collect [{elapsed_precise}] {bar:30} {pos}/{len} simulated s ({per_sec}), ETA {eta}",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        Self { bar }
    }

    /// Simulated seconds so far.
    pub fn set(&self, s: f64) {
        self.bar.set_position(s as u64);
    }

    /// Removes the bar.
    pub fn finish(&self) {
        self.bar.finish_and_clear();
    }
}
