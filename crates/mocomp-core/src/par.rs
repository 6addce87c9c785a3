/// Runs `f` over `jobs` on up to `max_threads` scoped threads. Results never
/// depend on the split: callers give every job its own inputs and RNG seed.
pub fn parallel_for_each<T: Send, F: Fn(T) + Sync>(jobs: Vec<T>, max_threads: usize, f: F) {
    let threads = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(max_threads.max(1));
    if threads <= 1 || jobs.len() <= 1 {
        jobs.into_iter().for_each(f);
        return;
    }
    let mut buckets: Vec<Vec<T>> = (0..threads).map(|_| Vec::new()).collect();
    for (i, j) in jobs.into_iter().enumerate() {
        buckets[i % threads].push(j);
    }
    let f = &f;
    std::thread::scope(|s| {
        let mut it = buckets.into_iter();
        let first = it.next();
        for b in it {
            s.spawn(move || b.into_iter().for_each(f));
        }
        if let Some(b) = first {
            b.into_iter().for_each(f);
        }
    });
}

#[cfg(test)]
mod tests {
    #[test]
    fn every_job_runs_once() {
        use std::sync::atomic::{AtomicUsize, Ordering};
        let sum = AtomicUsize::new(0);
        super::parallel_for_each((1..=10).collect(), 4, |i: usize| {
            sum.fetch_add(i, Ordering::Relaxed);
        });
        assert_eq!(sum.load(Ordering::Relaxed), 55);
    }
}
