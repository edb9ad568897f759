//! How many worker threads the CPU engines use.
//!
//! rayon's global pool has one thread per logical CPU unless told otherwise. Under a batch
//! scheduler that is wrong: a Slurm task given 1 CPU of a 64-CPU node would run 64 threads on it
//! (without cgroups nothing stops it), slowing itself and its neighbours. So the count follows the
//! allocation, by [`thread_count`]'s rule, and [`init_from_env`] applies it before any parallel work.

use crate::{Error, Result};

/// rayon's own variable: an explicit count [threads] that keeps precedence over the allocation.
pub const RAYON_NUM_THREADS: &str = "RAYON_NUM_THREADS";
/// Set by Slurm inside a job submitted with `--cpus-per-task`: the CPUs [count] given to each task.
pub const SLURM_CPUS_PER_TASK: &str = "SLURM_CPUS_PER_TASK";

/// The thread count [threads] the global pool should have, from the values of
/// [`RAYON_NUM_THREADS`] and [`SLURM_CPUS_PER_TASK`] (`None` where unset).
///
/// - `RAYON_NUM_THREADS`, when set, wins, with rayon's meaning: a whole number, 0 meaning one
///   thread per logical CPU (returned as `None`).
/// - Else `SLURM_CPUS_PER_TASK`, when set: a whole number >= 1.
/// - Else `None`: rayon's default, one thread per logical CPU.
///
/// A value that is not such a number is an error naming the variable (rayon would silently ignore
/// it, and a typo would quietly run on every CPU of the node).
pub fn thread_count(rayon: Option<&str>, slurm: Option<&str>) -> Result<Option<usize>> {
    if let Some(v) = rayon {
        let n = parse_count(
            RAYON_NUM_THREADS,
            v,
            "a whole number of threads (0: one per CPU)",
        )?;
        return Ok((n > 0).then_some(n));
    }
    if let Some(v) = slurm {
        let n = parse_count(SLURM_CPUS_PER_TASK, v, "a whole number of CPUs >= 1")?;
        if n == 0 {
            return Err(Error::invalid(SLURM_CPUS_PER_TASK, v, "must be >= 1"));
        }
        return Ok(Some(n));
    }
    Ok(None)
}

fn parse_count(var: &str, v: &str, what: &str) -> Result<usize> {
    // Only ASCII digits: `usize::from_str` would also take a leading `+`.
    if v.is_empty() || !v.bytes().all(|b| b.is_ascii_digit()) {
        return Err(Error::invalid(
            var,
            format!("{v:?}"),
            format!("must be {what}"),
        ));
    }
    v.parse()
        .map_err(|_| Error::invalid(var, v, format!("must be {what}")))
}

/// Reads [`RAYON_NUM_THREADS`] and [`SLURM_CPUS_PER_TASK`] from the environment and sizes rayon's
/// global pool by [`thread_count`]'s rule; returns the count set [threads], `None` where rayon's
/// default stands. Call it once, first thing, before anything runs on rayon (the global pool
/// cannot be resized once built: a later call fails).
pub fn init_from_env() -> Result<Option<usize>> {
    let read = |var: &str| -> Result<Option<String>> {
        match std::env::var_os(var) {
            None => Ok(None),
            Some(v) => v.into_string().map(Some).map_err(|v| {
                Error::invalid(
                    var,
                    v.to_string_lossy(),
                    "must be a whole number (not UTF-8)",
                )
            }),
        }
    };
    let (rayon, slurm) = (read(RAYON_NUM_THREADS)?, read(SLURM_CPUS_PER_TASK)?);
    let n = thread_count(rayon.as_deref(), slurm.as_deref())?;
    if let Some(n) = n {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build_global()
            .map_err(|e| Error::BackendUnavailable(format!("rayon pool of {n} threads: {e}")))?;
    }
    Ok(n)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unset_leaves_rayons_default() {
        assert_eq!(thread_count(None, None).unwrap(), None);
    }

    #[test]
    fn slurm_allocation_sets_the_count() {
        assert_eq!(thread_count(None, Some("1")).unwrap(), Some(1));
        assert_eq!(thread_count(None, Some("8")).unwrap(), Some(8));
    }

    #[test]
    fn rayon_variable_keeps_precedence() {
        assert_eq!(thread_count(Some("3"), Some("8")).unwrap(), Some(3));
        // 0 is rayon's "one per CPU", and it still overrides the allocation.
        assert_eq!(thread_count(Some("0"), Some("8")).unwrap(), None);
        // The allocation is not read at all then, so a bad one does not matter.
        assert_eq!(thread_count(Some("2"), Some("x")).unwrap(), Some(2));
    }

    #[test]
    fn invalid_values_name_the_variable() {
        for (rayon, slurm, var) in [
            (None, Some("0"), SLURM_CPUS_PER_TASK),
            (None, Some(""), SLURM_CPUS_PER_TASK),
            (None, Some("2(x3)"), SLURM_CPUS_PER_TASK),
            (None, Some("-1"), SLURM_CPUS_PER_TASK),
            (None, Some("+2"), SLURM_CPUS_PER_TASK),
            (None, Some("99999999999999999999999"), SLURM_CPUS_PER_TASK),
            (Some("four"), None, RAYON_NUM_THREADS),
            (Some(" 4"), Some("8"), RAYON_NUM_THREADS),
        ] {
            let e = thread_count(rayon, slurm).expect_err("invalid value accepted");
            let msg = e.to_string();
            assert!(msg.contains(var), "{msg}");
            assert!(!msg.contains('\n'), "one line: {msg}");
        }
    }
}
