//! Job states and the one table of allowed transitions. Every state change in the queue goes
//! through [`check`], so a transition not listed here cannot happen.

use serde::{Deserialize, Serialize};

/// Where a job is in its life.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum JobState {
    Queued,
    Running,
    Succeeded,
    Failed,
    Cancelled,
    /// The server stopped (crash or shutdown) while the job ran; resumable by the operator.
    Interrupted,
}

/// How a finished job ended, kept in history (bluesky's exit statuses).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ExitStatus {
    Success,
    Aborted,
    Failed,
}

/// The allowed transitions, with why each exists. Nothing leaves Succeeded, Failed or Cancelled.
pub const TRANSITIONS: &[(JobState, JobState, &str)] = &[
    (JobState::Queued, JobState::Running, "claimed by a worker"),
    (
        JobState::Queued,
        JobState::Cancelled,
        "cancelled before it started",
    ),
    (JobState::Running, JobState::Succeeded, "finished"),
    (
        JobState::Running,
        JobState::Failed,
        "failed, or out of attempts",
    ),
    (
        JobState::Running,
        JobState::Cancelled,
        "cancel honoured at a safe point",
    ),
    (
        JobState::Running,
        JobState::Queued,
        "transient failure: retry after backoff",
    ),
    (
        JobState::Running,
        JobState::Interrupted,
        "server stopped while it ran",
    ),
    (
        JobState::Interrupted,
        JobState::Queued,
        "resumed by the operator",
    ),
    (
        JobState::Interrupted,
        JobState::Cancelled,
        "abandoned by the operator",
    ),
];

impl JobState {
    pub const ALL: [JobState; 6] = [
        JobState::Queued,
        JobState::Running,
        JobState::Succeeded,
        JobState::Failed,
        JobState::Cancelled,
        JobState::Interrupted,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            JobState::Queued => "queued",
            JobState::Running => "running",
            JobState::Succeeded => "succeeded",
            JobState::Failed => "failed",
            JobState::Cancelled => "cancelled",
            JobState::Interrupted => "interrupted",
        }
    }

    pub fn parse(s: &str) -> Option<JobState> {
        JobState::ALL.into_iter().find(|v| v.as_str() == s)
    }

    /// No transition leaves this state.
    pub fn is_final(self) -> bool {
        !TRANSITIONS.iter().any(|(from, _, _)| *from == self)
    }

    /// The exit status recorded when a job enters this state, if it is an end state.
    pub fn exit_status(self) -> Option<ExitStatus> {
        match self {
            JobState::Succeeded => Some(ExitStatus::Success),
            JobState::Cancelled => Some(ExitStatus::Aborted),
            JobState::Failed => Some(ExitStatus::Failed),
            _ => None,
        }
    }
}

impl std::fmt::Display for JobState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Why the transition `from → to` is allowed, or `None` if it is not.
pub fn check(from: JobState, to: JobState) -> Option<&'static str> {
    TRANSITIONS
        .iter()
        .find(|(f, t, _)| *f == from && *t == to)
        .map(|(_, _, why)| *why)
}

#[cfg(test)]
mod tests {
    use super::*;
    use JobState::*;

    #[test]
    fn end_states_are_exactly_the_three_with_exit_status() {
        for s in JobState::ALL {
            assert_eq!(s.is_final(), s.exit_status().is_some(), "{s}");
        }
        assert!(Succeeded.is_final() && Failed.is_final() && Cancelled.is_final());
        assert!(
            !Interrupted.is_final(),
            "an interrupted sweep must stay resumable"
        );
    }

    #[test]
    fn table_allows_the_life_cycle_and_nothing_else() {
        let allowed = [
            (Queued, Running),
            (Queued, Cancelled),
            (Running, Succeeded),
            (Running, Failed),
            (Running, Cancelled),
            (Running, Queued),
            (Running, Interrupted),
            (Interrupted, Queued),
            (Interrupted, Cancelled),
        ];
        for from in JobState::ALL {
            for to in JobState::ALL {
                assert_eq!(
                    check(from, to).is_some(),
                    allowed.contains(&(from, to)),
                    "{from} -> {to}"
                );
            }
        }
        // A queued job cannot skip running, and nothing is resurrected.
        assert!(check(Queued, Succeeded).is_none());
        assert!(check(Cancelled, Queued).is_none());
        assert!(check(Succeeded, Running).is_none());
    }

    #[test]
    fn names_round_trip() {
        for s in JobState::ALL {
            assert_eq!(JobState::parse(s.as_str()), Some(s));
            assert_eq!(
                serde_json::to_string(&s).unwrap(),
                format!("\"{}\"", s.as_str())
            );
        }
    }
}
