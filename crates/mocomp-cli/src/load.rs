//! `mocomp load`: a bounded, self-stopping CPU and memory-bandwidth load,
//! for measuring the loop on a busy machine. Each thread streams through
//! its own buffer (reads, arithmetic, writes) until the time is up; it
//! touches nothing outside this process.

use crate::user;
use anyhow::Result;
use std::time::{Duration, Instant};

/// Runs `threads` busy threads for `seconds`, `memory_mb` MB streamed in
/// all; returns the passes made over the buffers.
pub fn run(threads: usize, seconds: f64, memory_mb: usize) -> Result<u64> {
    if !(1..=256).contains(&threads) {
        return Err(user("--threads must be 1..=256"));
    }
    if !(seconds.is_finite() && seconds > 0.0 && seconds <= 3600.0) {
        return Err(user("--seconds must be in (0, 3600]"));
    }
    if memory_mb > 16 << 10 {
        return Err(user("--memory-mb must be at most 16384"));
    }
    let until = Instant::now() + Duration::from_secs_f64(seconds);
    let per_thread = (memory_mb << 20) / threads / 8;
    let handles: Vec<_> = (0..threads)
        .map(|k| {
            std::thread::spawn(move || {
                let mut buf = vec![k as f64; per_thread.max(1024)];
                let mut passes = 0u64;
                let mut x = 1.0f64 + k as f64;
                while Instant::now() < until {
                    for v in buf.iter_mut() {
                        x = x.mul_add(1.000_000_1, *v * 1e-9);
                        *v = x;
                    }
                    passes += 1;
                }
                std::hint::black_box(x);
                passes
            })
        })
        .collect();
    let mut total = 0;
    for h in handles {
        total += h.join().unwrap_or(0);
    }
    Ok(total)
}
