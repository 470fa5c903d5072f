//! The job system: a durable SQLite queue, leases, and a worker pool that runs
//! the pipeline on a dedicated rayon pool. See docs/jobs.md for the state machine.

pub mod problem;
pub mod runner;
pub mod worker;

pub use runner::{JobRunner, PipelineRunner};
// the state machine is persisted by the store, which must not import the
// job system; it lives there and is re-exported here
pub use crate::store::JobState;
pub use worker::JobSystem;
