//! Sweep states and the one table of allowed transitions, the sweep's counterpart of
//! [`crate::queue::state`]. [`Store::sweep_transition`](super::Store::sweep_transition) refuses
//! anything not listed here, and only the service layer calls it, in the same transaction as
//! the change of the sweep's job.
//!
//! A sweep follows its job (the service maps each job state onto a sweep state): queued with
//! it, running once claimed, completed / aborted / failed / interrupted when the job ends so,
//! queued again for a retry or a resume. Only `paused` is the sweep's own: the job keeps
//! running while the executor waits at a safe point.

use serde::{Deserialize, Serialize};

/// Life of a sweep as the operator sees it (the job that runs it has its own states).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SweepState {
    Queued,
    Running,
    Paused,
    Completed,
    Aborted,
    Failed,
    Interrupted,
}

/// The allowed transitions, with why each exists. Nothing leaves Completed, Aborted or Failed.
pub const TRANSITIONS: &[(SweepState, SweepState, &str)] = &[
    (
        SweepState::Queued,
        SweepState::Running,
        "its job was claimed",
    ),
    (
        SweepState::Queued,
        SweepState::Aborted,
        "cancelled before it ran",
    ),
    (
        SweepState::Running,
        SweepState::Paused,
        "paused at a safe point",
    ),
    (
        SweepState::Running,
        SweepState::Completed,
        "every step stored",
    ),
    (
        SweepState::Running,
        SweepState::Aborted,
        "cancelled by the operator",
    ),
    (
        SweepState::Running,
        SweepState::Failed,
        "failed, or out of attempts",
    ),
    (
        SweepState::Running,
        SweepState::Interrupted,
        "the server stopped while it ran",
    ),
    (
        SweepState::Running,
        SweepState::Queued,
        "transient failure: retry after backoff",
    ),
    (
        SweepState::Paused,
        SweepState::Running,
        "resumed by the operator",
    ),
    (
        SweepState::Paused,
        SweepState::Aborted,
        "cancelled while paused",
    ),
    (
        SweepState::Paused,
        SweepState::Failed,
        "failed while paused",
    ),
    (
        SweepState::Paused,
        SweepState::Completed,
        "every step stored (the job ended before the resume was recorded)",
    ),
    (
        SweepState::Paused,
        SweepState::Queued,
        "transient failure while paused: retry after backoff",
    ),
    (
        SweepState::Paused,
        SweepState::Interrupted,
        "the server stopped while it was paused",
    ),
    (
        SweepState::Interrupted,
        SweepState::Queued,
        "resumed by the operator",
    ),
    (
        SweepState::Interrupted,
        SweepState::Aborted,
        "abandoned by the operator",
    ),
];

impl SweepState {
    pub const ALL: [SweepState; 7] = [
        SweepState::Queued,
        SweepState::Running,
        SweepState::Paused,
        SweepState::Completed,
        SweepState::Aborted,
        SweepState::Failed,
        SweepState::Interrupted,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            SweepState::Queued => "queued",
            SweepState::Running => "running",
            SweepState::Paused => "paused",
            SweepState::Completed => "completed",
            SweepState::Aborted => "aborted",
            SweepState::Failed => "failed",
            SweepState::Interrupted => "interrupted",
        }
    }

    pub fn parse(s: &str) -> Option<SweepState> {
        SweepState::ALL.into_iter().find(|v| v.as_str() == s)
    }

    /// No transition leaves this state.
    pub fn is_final(self) -> bool {
        !TRANSITIONS.iter().any(|(from, _, _)| *from == self)
    }
}

impl std::fmt::Display for SweepState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Why the transition `from → to` is allowed, or `None` if it is not.
pub fn check(from: SweepState, to: SweepState) -> Option<&'static str> {
    TRANSITIONS
        .iter()
        .find(|(f, t, _)| *f == from && *t == to)
        .map(|(_, _, why)| *why)
}

#[cfg(test)]
mod tests {
    use super::*;
    use SweepState::*;

    #[test]
    fn table_allows_the_life_cycle_and_nothing_else() {
        let allowed = [
            (Queued, Running),
            (Queued, Aborted),
            (Running, Paused),
            (Running, Completed),
            (Running, Aborted),
            (Running, Failed),
            (Running, Interrupted),
            (Running, Queued),
            (Paused, Running),
            (Paused, Aborted),
            (Paused, Failed),
            (Paused, Completed),
            (Paused, Queued),
            (Paused, Interrupted),
            (Interrupted, Queued),
            (Interrupted, Aborted),
        ];
        for from in SweepState::ALL {
            for to in SweepState::ALL {
                assert_eq!(
                    check(from, to).is_some(),
                    allowed.contains(&(from, to)),
                    "{from} -> {to}"
                );
            }
        }
        for s in [Completed, Aborted, Failed] {
            assert!(s.is_final(), "{s}");
        }
        for s in [Queued, Running, Paused, Interrupted] {
            assert!(!s.is_final(), "{s}");
        }
    }

    #[test]
    fn names_round_trip() {
        for s in SweepState::ALL {
            assert_eq!(SweepState::parse(s.as_str()), Some(s));
            assert_eq!(
                serde_json::to_string(&s).unwrap(),
                format!("\"{}\"", s.as_str())
            );
        }
    }
}
