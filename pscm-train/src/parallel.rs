//! The threads of the trainer's passes, and results that do not depend on their number.
//!
//! A pass splits its work into pieces fixed by the data alone (row chunks of
//! [`crate::linalg::rows::CHUNK`], one trajectory of a mini-batch), computes the pieces on up
//! to [`jobs`] threads, and combines their results in piece order on the calling thread. The
//! arithmetic of every piece and the order of every sum are therefore the same on 1 thread or
//! on 16: the same seed gives the same bits (`--jobs` changes the time, never the model).
//!
//! The number of threads is a process-wide setting ([`set_jobs`], from `--jobs`) that a
//! thread may narrow for the work it runs ([`with_jobs`]): `tune`'s trials, already one per
//! core, run their fits on one thread each.

use std::cell::Cell;
use std::panic::{self, AssertUnwindSafe};
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc;

/// The process-wide thread count; 0 means every core.
static JOBS: AtomicUsize = AtomicUsize::new(0);

/// Most threads a pass starts, whatever is asked (`--jobs` takes at most this).
pub const MAX_JOBS: usize = 256;

thread_local! {
    /// This thread's narrower count, if [`with_jobs`] set one.
    static LOCAL_JOBS: Cell<Option<usize>> = const { Cell::new(None) };
}

/// Sets the number of threads of every pass (0: every core the system reports; at most
/// [`MAX_JOBS`]).
pub fn set_jobs(n: usize) {
    JOBS.store(n.min(MAX_JOBS), Ordering::Relaxed);
}

/// The cores the system reports (1 if it cannot tell).
pub fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// The number of threads a pass started on this thread uses.
pub fn jobs() -> usize {
    LOCAL_JOBS
        .with(Cell::get)
        .unwrap_or_else(|| match JOBS.load(Ordering::Relaxed) {
            0 => cores(),
            n => n,
        })
}

/// Runs `f` with passes on this thread limited to `n` threads (at least 1).
pub fn with_jobs<R>(n: usize, f: impl FnOnce() -> R) -> R {
    let before = LOCAL_JOBS.with(|j| j.replace(Some(n.max(1))));
    // Restored on unwind too, so a caught panic leaves the thread as it was.
    struct Restore(Option<usize>);
    impl Drop for Restore {
        fn drop(&mut self) {
            LOCAL_JOBS.with(|j| j.set(self.0));
        }
    }
    let _restore = Restore(before);
    f()
}

/// `f(i, &items[i])` for every item on up to `jobs` threads (taking items as they finish);
/// the results in item order. Each worker's own passes run on `max(1, jobs() / workers)`
/// threads, so nested parallelism does not oversubscribe the cores.
pub fn map<T: Sync, R: Send>(
    jobs: usize,
    items: &[T],
    f: impl Fn(usize, &T) -> R + Sync,
) -> Vec<R> {
    let workers = jobs.clamp(1, items.len().max(1));
    if workers == 1 {
        return items.iter().enumerate().map(|(i, x)| f(i, x)).collect();
    }
    let inner = (self::jobs() / workers).max(1);
    let next = AtomicUsize::new(0);
    let out: Mutex<Vec<Option<R>>> = Mutex::new((0..items.len()).map(|_| None).collect());
    let take_items = || {
        with_jobs(inner, || {
            loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                if i >= items.len() {
                    break;
                }
                let r = f(i, &items[i]);
                out.lock().unwrap_or_else(|e| e.into_inner())[i] = Some(r);
            }
        })
    };
    std::thread::scope(|s| {
        // The calling thread is a worker too: a thread the system refuses is one fewer, and
        // with none spawned the caller takes every item.
        for _ in 1..workers {
            let _ = std::thread::Builder::new().spawn_scoped(s, take_items);
        }
        take_items();
    });
    out.into_inner()
        .unwrap_or_else(|e| e.into_inner())
        .into_iter()
        .map(|r| r.expect("every item ran"))
        .collect()
}

/// An ordered pass over `pieces` pieces: for piece i in order, `prepare(i)` on the calling
/// thread (what must be drawn in sequence, such as random numbers), `work(&mut scratch, i,
/// input)` on whichever worker is free (each worker keeps its own `scratch`), then
/// `combine(i, result)` on the calling thread in piece order. At most two pieces per thread
/// are in flight, so memory is bounded by the threads, not the pieces. A panic in `work`
/// reaches the caller.
pub fn ordered<I: Send, S: Default, R: Send>(
    pieces: usize,
    mut prepare: impl FnMut(usize) -> I,
    work: impl Fn(&mut S, usize, I) -> R + Sync,
    mut combine: impl FnMut(usize, R),
) {
    let threads = jobs().clamp(1, pieces.max(1));
    if threads == 1 {
        return serially(pieces, &mut prepare, &work, &mut combine);
    }
    let (to_workers, queue) = mpsc::channel::<(usize, I)>();
    let (to_main, results) = mpsc::channel::<(usize, std::thread::Result<R>)>();
    let queue = Mutex::new(queue);
    let mut failure = None;
    std::thread::scope(|scope| {
        let mut workers = 0;
        for _ in 0..threads {
            let (work, queue, to_main) = (&work, &queue, to_main.clone());
            // A thread the system refuses is one worker fewer (none: the caller does it all).
            let spawned = std::thread::Builder::new().spawn_scoped(scope, move || {
                let mut scratch = S::default();
                loop {
                    // The lock is held only to take a piece, not to work on it.
                    let next = queue.lock().unwrap_or_else(|e| e.into_inner()).recv();
                    let Ok((i, input)) = next else { break };
                    let r = panic::catch_unwind(AssertUnwindSafe(|| work(&mut scratch, i, input)));
                    let failed = r.is_err();
                    if to_main.send((i, r)).is_err() || failed {
                        break;
                    }
                }
            });
            workers += usize::from(spawned.is_ok());
        }
        drop(to_main);
        if workers == 0 {
            return serially(pieces, &mut prepare, &work, &mut combine);
        }
        // Results come back in any order; each waits in `pending` until its turn.
        let in_flight = 2 * threads;
        let mut pending: Vec<Option<R>> = (0..in_flight).map(|_| None).collect();
        let (mut sent, mut done) = (0, 0);
        while done < pieces {
            while sent < pieces && sent < done + in_flight {
                // The workers outlive the sends: they stop only when `to_workers` is dropped.
                let _ = to_workers.send((sent, prepare(sent)));
                sent += 1;
            }
            match results.recv() {
                Ok((i, Ok(r))) => pending[i % in_flight] = Some(r),
                Ok((_, Err(payload))) => {
                    failure = Some(payload);
                    break;
                }
                Err(_) => break,
            }
            while let Some(r) = pending[done % in_flight].take() {
                combine(done, r);
                done += 1;
                if done == pieces {
                    break;
                }
            }
        }
        // Ends the workers (each sees the closed queue), which the scope then joins.
        drop(to_workers);
    });
    if let Some(payload) = failure {
        panic::resume_unwind(payload);
    }
}

/// [`ordered`] on the calling thread alone.
fn serially<I, S: Default, R>(
    pieces: usize,
    prepare: &mut impl FnMut(usize) -> I,
    work: &impl Fn(&mut S, usize, I) -> R,
    combine: &mut impl FnMut(usize, R),
) {
    let mut scratch = S::default();
    for i in 0..pieces {
        let input = prepare(i);
        combine(i, work(&mut scratch, i, input));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The combine order, the prepared inputs and a float sum are the same on any thread count.
    #[test]
    fn an_ordered_pass_has_the_same_result_on_every_thread_count() {
        let run = |n: usize| {
            with_jobs(n, || {
                let mut drawn = 0u64;
                let mut order = Vec::new();
                let mut sum = 0.0f64;
                ordered(
                    37,
                    |i| {
                        drawn = drawn
                            .wrapping_mul(6364136223846793005)
                            .wrapping_add(i as u64);
                        drawn
                    },
                    |count: &mut usize, i, x| {
                        *count += 1;
                        // Uneven work, so workers finish out of order.
                        let spin = (x % 7) as usize * 1000;
                        let v: f64 = (0..spin).map(|k| (k as f64).sqrt()).sum();
                        (i as f64).sqrt() * 1e-3 + v * 1e-12
                    },
                    |i, r| {
                        order.push(i);
                        sum += r;
                    },
                );
                (order, sum.to_bits())
            })
        };
        let one = run(1);
        assert_eq!(one.0, (0..37).collect::<Vec<_>>());
        for n in [2, 3, 8, 64] {
            assert_eq!(run(n), one, "{n} threads");
        }
    }

    #[test]
    fn a_panicking_piece_reaches_the_caller() {
        let caught = std::panic::catch_unwind(|| {
            with_jobs(2, || {
                ordered(
                    9,
                    |i| i,
                    |_: &mut (), i, _| assert!(i != 5, "piece 5"),
                    |_, _| {},
                )
            })
        });
        assert!(caught.is_err());
        // with_jobs restored the thread's setting on the unwind.
        assert!(LOCAL_JOBS.with(Cell::get).is_none());
    }

    #[test]
    fn map_keeps_item_order_and_narrows_the_workers_passes() {
        let items: Vec<usize> = (0..20).collect();
        let out = with_jobs(4, || map(2, &items, |i, &x| (i, x * x, jobs())));
        for (i, &(j, sq, inner)) in out.iter().enumerate() {
            assert_eq!((j, sq, inner), (i, i * i, 2));
        }
    }
}
