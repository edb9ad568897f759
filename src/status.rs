//! One status code space for every engine: the step kernels and backends ([`crate::Batch`]),
//! the Monte Carlo engines and their outcomes, the stepping API ([`crate::sim::Sim`]) and the
//! datasets. A code means one thing everywhere: 0 is a drone still flying, every other code a
//! drone stopped, and why. The kernels get the codes from [`Status::ALL`] (`STATUS_ACTIVE`,
//! `STATUS_DIVERGED`, ..., generated into the WGSL prelude by `backend::gpu::shaders`).
//!
//! Stored codes. Datasets (the `status` column of `trajectories.parquet` / npz and of the raw
//! rows, as their `sample_semantics` documents: "status 0 while flying, else the event code (1
//! diverged, 2 ground, 3 tilt, 4 position_error)") hold [`Status::code`] unmapped: a recorded
//! row is one of a drone flying ([`Status::Active`]) or frozen at one of those four events, whose
//! codes are the ones datasets have always stored (pinned by a test below). A drone that has
//! flown the whole duration ([`Status::Success`]) stops after the last recorded step, and
//! [`Status::PitchGuard`] is raised by the step API only, so neither code reaches a dataset.
//! summary.json and outcomes.parquet store names ([`Status::name`]), not codes.

/// What happened to a drone. Stored as `u32` in batches, GPU buffers and
/// [`crate::sim::Sim::status_codes`], as `u8` in datasets.
#[derive(
    Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "snake_case")]
#[repr(u32)]
#[non_exhaustive]
pub enum Status {
    /// Still flying (integrating).
    Active = 0,
    /// A step produced a NaN or infinity; the drone keeps its last finite state, frozen (the
    /// step API's `non_finite`).
    Diverged = 1,
    /// Altitude fell below `outcome.ground_altitude` (Monte Carlo).
    Ground = 2,
    /// Tilt exceeded `outcome.max_tilt` (Monte Carlo).
    Tilt = 3,
    /// Distance to the setpoint exceeded `outcome.max_position_error` (Monte Carlo).
    PositionError = 4,
    /// |theta| reached the singularity guard (step API, models A and B); frozen at that state.
    PitchGuard = 5,
    /// Flew the scenario's whole duration without an event and stopped there (the outcome of
    /// a Monte Carlo drone that succeeded; the end of a stepping-API episode).
    Success = 6,
}

impl Status {
    /// Every status, in code order.
    pub const ALL: [Status; 7] = [
        Status::Active,
        Status::Diverged,
        Status::Ground,
        Status::Tilt,
        Status::PositionError,
        Status::PitchGuard,
        Status::Success,
    ];

    /// The outcomes a Monte Carlo study reports (`status_counts` of summary.json).
    pub const OUTCOMES: [Status; 5] = [
        Status::Success,
        Status::Diverged,
        Status::Ground,
        Status::Tilt,
        Status::PositionError,
    ];

    /// The status of `code`, if it is one.
    pub fn from_code(code: u32) -> Option<Status> {
        Self::ALL.get(code as usize).copied()
    }

    /// The code (kernels, batches, the stepping API, datasets).
    pub const fn code(self) -> u32 {
        self as u32
    }

    /// Whether the drone is still flying.
    pub const fn is_active(self) -> bool {
        matches!(self, Status::Active)
    }

    /// snake_case name, as in summary.json and outcomes.parquet: `success`, `diverged`,
    /// `ground`, `tilt`, `position_error` (and `active`, `pitch_guard`).
    pub const fn name(self) -> &'static str {
        match self {
            Status::Active => "active",
            Status::Diverged => "diverged",
            Status::Ground => "ground",
            Status::Tilt => "tilt",
            Status::PositionError => "position_error",
            Status::PitchGuard => "pitch_guard",
            Status::Success => "success",
        }
    }

    /// Name of a batch drone's status as `quadbatch simulate` prints it: the step API's
    /// `active`, `non_finite` (for [`Status::Diverged`]) and `pitch_guard`; [`Status::name`]
    /// otherwise.
    pub const fn step_name(self) -> &'static str {
        match self {
            Status::Diverged => "non_finite",
            s => s.name(),
        }
    }

    /// WGSL name of the code (`STATUS_ACTIVE`, ...), generated into every kernel's prelude.
    pub const fn wgsl_name(self) -> &'static str {
        match self {
            Status::Active => "STATUS_ACTIVE",
            Status::Diverged => "STATUS_DIVERGED",
            Status::Ground => "STATUS_GROUND",
            Status::Tilt => "STATUS_TILT",
            Status::PositionError => "STATUS_POSITION_ERROR",
            Status::PitchGuard => "STATUS_PITCH_GUARD",
            Status::Success => "STATUS_SUCCESS",
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_are_their_index() {
        for (k, s) in Status::ALL.into_iter().enumerate() {
            assert_eq!(s.code() as usize, k);
            assert_eq!(Status::from_code(k as u32), Some(s));
        }
        assert_eq!(Status::from_code(Status::ALL.len() as u32), None);
    }

    #[test]
    fn dataset_codes_are_the_documented_ones() {
        // The codes datasets store, as `sample_semantics` (src/mc/record/mod.rs) and the plots
        // (src/plot/) read them: they must never change.
        let want = [
            (Status::Active, 0, "active"),
            (Status::Diverged, 1, "diverged"),
            (Status::Ground, 2, "ground"),
            (Status::Tilt, 3, "tilt"),
            (Status::PositionError, 4, "position_error"),
        ];
        for (s, code, name) in want {
            assert_eq!((s.code(), s.name()), (code, name));
        }
    }
}
