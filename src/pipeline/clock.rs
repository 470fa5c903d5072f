//! The stage clock: stage wall times, overall progress, cancellation between stages.

use super::{stage, Metric, PipelineError, Progress};
use crate::cancel::CancelFlag;
use std::time::Instant;

/// Relative cost of each stage of `scanner` and `manual`, for the overall progress fraction.
pub(super) const FIXED_WEIGHTS: &[(&str, f64)] = &[
    (stage::LOAD, 0.25),
    (stage::TRANSFORM, 0.05),
    (stage::RESAMPLE, 0.5),
    (stage::WRITE, 0.2),
];

/// Relative cost of each stage of the automatic methods.
pub(super) const AUTOMATIC_WEIGHTS: &[(&str, f64)] = &[
    (stage::LOAD, 0.05),
    (stage::SEGMENT, 0.24),
    (stage::SURFACES, 0.06),
    (stage::LANDMARKS, 0.04),
    (stage::COARSE, 0.01),
    (stage::REGISTER, 0.25),
    (stage::COMPARE, 0.1),
    (stage::RESAMPLE, 0.15),
    (stage::WRITE, 0.1),
];

/// Records stage times and turns within-stage fractions into overall progress.
pub(super) struct StageClock<'a> {
    progress: &'a dyn Progress,
    cancel: &'a CancelFlag,
    weights: &'static [(&'static str, f64)],
    done_weight: f64,
    current: Option<(&'static str, f64, Instant)>,
    seconds: Vec<(String, f64)>,
}

impl<'a> StageClock<'a> {
    pub(super) fn new(
        progress: &'a dyn Progress,
        cancel: &'a CancelFlag,
        weights: &'static [(&'static str, f64)],
    ) -> Self {
        StageClock {
            progress,
            cancel,
            weights,
            done_weight: 0.0,
            current: None,
            seconds: Vec::new(),
        }
    }

    /// Ends the running stage and starts `name`, unless the job was cancelled.
    pub(super) fn begin(&mut self, name: &'static str) -> Result<(), PipelineError> {
        self.end();
        if self.cancel.is_cancelled() {
            return Err(PipelineError::Cancelled);
        }
        let weight = self
            .weights
            .iter()
            .find(|(n, _)| *n == name)
            .map_or(0.0, |(_, w)| *w);
        self.current = Some((name, weight, Instant::now()));
        self.progress.update(name, self.done_weight);
        Ok(())
    }

    /// Within-stage progress (0–1).
    pub(super) fn advance(&self, within: f64) {
        if let Some((name, weight, _)) = self.current {
            self.progress
                .update(name, self.done_weight + weight * within.clamp(0.0, 1.0));
        }
    }

    /// Ends the running stage, if any.
    pub(super) fn end(&mut self) {
        if let Some((name, weight, started)) = self.current.take() {
            self.seconds
                .push((name.to_owned(), started.elapsed().as_secs_f64()));
            self.done_weight += weight;
        }
    }

    /// Wall time (s) of every finished stage, in order.
    pub(super) fn seconds(&self) -> &[(String, f64)] {
        &self.seconds
    }

    /// `stage.<name>.wall_time` of every finished stage, in order.
    pub(super) fn stage_metrics(&self) -> Vec<Metric> {
        self.seconds
            .iter()
            .map(|(name, s)| Metric::new(format!("stage.{name}.wall_time"), *s, "s"))
            .collect()
    }

    /// Reports the whole run done (its last stage is `write`).
    pub(super) fn finished(&self) {
        self.progress.update(stage::WRITE, 1.0);
    }
}
