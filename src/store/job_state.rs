//! The job state machine (written out in docs/jobs.md).
//!
//! ```text
//!             submit
//!               │
//!               ▼        claim (attempts += 1, lease)
//!   ┌──────▶ queued ────────────────────────────▶ running ──▶ succeeded
//!   │           │                                   │  │
//!   │           │ cancel                  cancel /  │  └──▶ failed   (permanent error, or
//!   │           ▼                       honoured    │                 attempts exhausted)
//!   │       cancelled ◀─────────────────────────────┘
//!   │                                               │
//!   └───────────────────────────────────────────────┘
//!     retry after backoff (panic, I/O error, expired lease) while attempts < max;
//!     release on shutdown (attempt not counted)
//! ```

use serde::{Deserialize, Serialize};

/// Where a job is in its life. `succeeded`, `failed` and `cancelled` are terminal.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum JobState {
    /// Waiting for a worker (possibly until `run_at`, after a retry backoff).
    Queued,
    /// Leased by a worker that is running the pipeline.
    Running,
    /// Finished; artifacts are available.
    Succeeded,
    /// Finished with an error (see the job's `error`).
    Failed,
    /// Stopped at the user's request.
    Cancelled,
}

impl JobState {
    /// Every state, in lifecycle order.
    pub const ALL: [JobState; 5] = [
        JobState::Queued,
        JobState::Running,
        JobState::Succeeded,
        JobState::Failed,
        JobState::Cancelled,
    ];

    /// The stored and API spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            JobState::Queued => "queued",
            JobState::Running => "running",
            JobState::Succeeded => "succeeded",
            JobState::Failed => "failed",
            JobState::Cancelled => "cancelled",
        }
    }

    /// Parses the stored spelling.
    pub fn parse(s: &str) -> Option<Self> {
        JobState::ALL.into_iter().find(|st| st.as_str() == s)
    }

    /// Whether no transition leaves this state.
    pub fn is_terminal(self) -> bool {
        matches!(
            self,
            JobState::Succeeded | JobState::Failed | JobState::Cancelled
        )
    }

    /// Whether the machine allows `self → next`.
    pub fn can_become(self, next: JobState) -> bool {
        use JobState::*;
        matches!(
            (self, next),
            (Queued, Running)
                | (Queued, Cancelled)
                | (Running, Succeeded)
                | (Running, Failed)
                | (Running, Cancelled)
                | (Running, Queued)
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn terminal_states_have_no_way_out() {
        for from in JobState::ALL.into_iter().filter(|s| s.is_terminal()) {
            for to in JobState::ALL {
                assert!(!from.can_become(to), "{from:?} -> {to:?}");
            }
        }
    }

    #[test]
    fn spelling_round_trips() {
        for s in JobState::ALL {
            assert_eq!(JobState::parse(s.as_str()), Some(s));
            assert_eq!(serde_json::to_value(s).unwrap(), s.as_str());
        }
        assert_eq!(JobState::parse("done"), None);
    }
}
