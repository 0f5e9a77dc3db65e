//! Thread pools and determinism.
//!
//! Work is split into tasks whose results do not depend on which thread runs them, so output is
//! bit-identical for any thread count. Random draws come from one stream per (seed, trajectory,
//! purpose), never from shared state.
//!
//! Rayon's global pool does not survive `fork()`: a forked child (multiprocessing, DataLoader
//! workers) that submitted work to it would wait forever. A `pthread_atfork` child hook marks the
//! process, and from then on every call runs on a fresh pool of its own.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Once;

use rand::SeedableRng;
use rand_xoshiro::Xoshiro256PlusPlus;

use crate::error::{Error, Result};

static FORKED: AtomicBool = AtomicBool::new(false);
static REGISTER_FORK_HOOK: Once = Once::new();

extern "C" fn mark_forked_child() {
    FORKED.store(true, Ordering::SeqCst);
}

fn register_fork_hook() {
    REGISTER_FORK_HOOK.call_once(|| {
        // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
        unsafe {
            libc::pthread_atfork(None, None, Some(mark_forked_child));
        }
    });
}

/// Runs `work` on `threads` threads (`None`: all cores, through rayon's global pool).
///
/// # Errors
/// [`Error::Value`] for `threads == Some(0)`, [`Error::ThreadPool`] if no pool could be built.
pub fn run<T: Send>(threads: Option<usize>, work: impl FnOnce() -> T + Send) -> Result<T> {
    register_fork_hook();
    if threads == Some(0) {
        return Err(Error::value(
            "threads",
            "must be >= 1 (or None for all cores)",
        ));
    }
    if threads.is_none() && !FORKED.load(Ordering::SeqCst) {
        return Ok(work());
    }
    let n = threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, std::num::NonZero::get));
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .build()
        .map_err(|e| Error::ThreadPool {
            threads: n,
            reason: e.to_string(),
        })?;
    Ok(pool.install(work))
}

/// What a random stream is used for; part of its key so streams never overlap.
#[derive(Debug, Clone, Copy)]
#[repr(u64)]
pub enum Stream {
    /// Process noise added to the state after each step.
    ProcessNoise = 1,
    /// Measurement noise added to returned states.
    MeasurementNoise = 2,
}

fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The random stream of one trajectory: a function of (seed, trajectory, purpose) only.
pub fn stream_rng(seed: u64, trajectory: usize, stream: Stream) -> Xoshiro256PlusPlus {
    let key = splitmix64(splitmix64(seed ^ splitmix64(trajectory as u64)) ^ stream as u64);
    Xoshiro256PlusPlus::seed_from_u64(key)
}
