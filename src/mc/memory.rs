//! Host memory a run needs and what the machine has available.

use super::{ACTION_WIDTH, DroneOutcome, DroneSetup, Plan};
use crate::engine::{Engine, cpu, gpu, reference};
use crate::error::{Error, Result};

/// Host memory [B] the engines need per simulated drone beyond the study's fixed costs: each
/// drone's outcome (held until `outcomes.parquet` is written, once more while the engine's
/// parts are joined) with its final state, the index order, and the engine's own state of it
/// (the CPU engine keeps every lane group alive through a recording).
pub fn host_bytes_per_drone(plan: &Plan, engine: &Engine) -> u64 {
    let outcome = std::mem::size_of::<DroneOutcome>() as u64;
    // The final state's heap block, rounded up to the allocator's 16 B with its header.
    let state = (plan.model.state_dim() as u64 * 8 + 8).next_multiple_of(16) + 16;
    let order = 2 * std::mem::size_of::<u64>() as u64 + 4;
    let engine_state = match engine {
        Engine::Cpu if plan.record.is_some() => cpu::lane_bytes_per_drone(plan),
        _ => 0,
    };
    2 * outcome + state + order + engine_state
}

/// Memory available to this process [B]: `MemAvailable` of `/proc/meminfo`, bounded by what
/// its cgroup and every cgroup above it still allow (limit less usage: a Slurm job's limit sits
/// on an ancestor of the task's cgroup; a container's on its own), cgroup v2 or v1; `None`
/// where `/proc/meminfo` cannot be read.
pub fn available_memory() -> Option<u64> {
    let meminfo = std::fs::read_to_string("/proc/meminfo").ok()?;
    let mut avail = meminfo
        .lines()
        .find_map(|l| l.strip_prefix("MemAvailable:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok())?
        .saturating_mul(1024);
    let num = |p: std::path::PathBuf| -> Option<u64> {
        std::fs::read_to_string(p).ok()?.trim().parse().ok()
    };
    let cgroups = std::fs::read_to_string("/proc/self/cgroup").unwrap_or_default();
    for line in cgroups.lines() {
        let mut f = line.splitn(3, ':');
        let (_, controllers, path) = (f.next(), f.next().unwrap_or(""), f.next().unwrap_or(""));
        let (root, limit, usage) = if controllers.is_empty() {
            ("/sys/fs/cgroup", "memory.max", "memory.current")
        } else if controllers.split(',').any(|c| c == "memory") {
            (
                "/sys/fs/cgroup/memory",
                "memory.limit_in_bytes",
                "memory.usage_in_bytes",
            )
        } else {
            continue;
        };
        let mut dir = std::path::PathBuf::from(root).join(path.trim_start_matches('/'));
        loop {
            if let Some(l) = num(dir.join(limit)) {
                let used = num(dir.join(usage)).unwrap_or(0);
                avail = avail.min(l.saturating_sub(used));
            }
            if dir.as_os_str().len() <= root.len() || !dir.pop() {
                break;
            }
        }
    }
    Some(avail)
}

/// Refuses a run of drones `range` whose host memory ([`host_bytes_per_drone`]) exceeds what
/// the machine has available, before anything runs, with the figures and the shard count the
/// whole study would need.
pub fn check_memory(plan: &Plan, range: &core::ops::Range<u64>, engine: &Engine) -> Result<()> {
    let n = range.end - range.start;
    let per = host_bytes_per_drone(plan, engine);
    let need = n.saturating_mul(per);
    let Some(avail) = available_memory() else {
        return Ok(());
    };
    if need > avail {
        // Half the available memory per shard, for the whole study, not just this range.
        let shards = plan
            .drones
            .saturating_mul(per)
            .div_ceil((avail / 2).max(1))
            .max(2);
        return Err(too_large(
            n,
            engine,
            per,
            avail,
            &format!("split the study with --shard k/M (M >= {shards}) and merge the shards"),
        ));
    }
    Ok(())
}

/// The error of `n` drones needing `per` bytes each of host memory where `avail` are free.
fn too_large(n: u64, engine: &Engine, per: u64, avail: u64, advice: &str) -> Error {
    Error::BatchTooLarge {
        requested: n,
        reason: format!(
            "the {} engine needs about {:.1} GiB of host memory ({per} B per drone), {:.1} GiB available; {advice}",
            engine.name(),
            n.saturating_mul(per) as f64 / (1u64 << 30) as f64,
            avail as f64 / (1u64 << 30) as f64,
        ),
    }
}

/// Fails before anything is allocated when `n` drones of the stepping API would not fit in host
/// memory: the lent buffers, the draws and the engine's resident state of each drone.
pub fn check_memory_sim(plan: &Plan, n: u64, engine: &Engine) -> Result<()> {
    let dim = plan.model.state_dim() as u64;
    let buffers = dim * 4 + 8 + 4 * ACTION_WIDTH as u64 + 4;
    let setup = std::mem::size_of::<DroneSetup>() as u64;
    let resident = match engine {
        Engine::Cpu => cpu::lane_bytes_per_drone(plan),
        Engine::Reference => reference::resident_bytes_per_drone(plan),
        // Host columns during the upload.
        Engine::Gpu(_) => {
            ((dim as usize
                + gpu::DYN_COLUMNS
                + gpu::PARAM_COLUMNS
                + gpu::FLAG_COLUMNS
                + gpu::FAULT_COLUMNS)
                * 4) as u64
        }
    };
    let per = buffers + setup + resident;
    let need = n.saturating_mul(per);
    if let Some(avail) = available_memory()
        && need > avail
    {
        return Err(too_large(
            n,
            engine,
            per,
            avail,
            "fly fewer drones per batch (first_drone splits a study)",
        ));
    }
    Ok(())
}
