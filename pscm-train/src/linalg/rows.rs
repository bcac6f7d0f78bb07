//! [`Rows`]: a matrix of N samples produced chunk by chunk, never stored whole.
//!
//! Random Fourier features are `N×2D` and tensor features `N×p²`; at 64× the synthetic
//! training set these would be gigabytes. Every consumer (randomised SVD, ridge regression)
//! needs only running sums over rows, so a feature matrix is a recipe that fills a chunk of
//! rows on demand: memory stays `O(chunk·dim)`, time `O(N)`.
//!
//! The chunks are fixed by N alone ([`CHUNK`] rows each) and computed on up to
//! [`crate::parallel::jobs`] threads; their results combine in chunk order on the calling
//! thread ([`Rows::map_chunks`]), so every sum has the same terms in the same order on any
//! number of threads.

use crate::parallel;
use faer::{Mat, MatRef};

/// Largest recipe (bytes) that [`Rows::cached`] keeps in memory for the passes of an
/// algorithm; larger ones are recomputed chunk by chunk on each pass.
pub const CACHE_BYTES: usize = 64 << 20;

/// Rows per chunk.
pub const CHUNK: usize = 256;

/// A [`with_row_progress`] hook.
type RowHook = std::rc::Rc<dyn Fn(usize)>;

thread_local! {
    /// What [`with_row_progress`] set on this thread: told the rows of each chunk combined.
    static ROW_PROGRESS: std::cell::RefCell<Option<RowHook>> =
        const { std::cell::RefCell::new(None) };
}

/// Runs `body` with `report(rows)` called on this thread each time a pass over [`Rows`]
/// started on it has combined a chunk (`rows` its row count), so that a long fit can show how
/// fast its passes go. Passes run on other threads (a trial of `tune`) report nothing.
pub fn with_row_progress<R>(report: impl Fn(usize) + 'static, body: impl FnOnce() -> R) -> R {
    let before = ROW_PROGRESS.with(|p| p.replace(Some(std::rc::Rc::new(report))));
    // Restored on unwind too.
    struct Restore(Option<RowHook>);
    impl Drop for Restore {
        fn drop(&mut self) {
            ROW_PROGRESS.with(|p| *p.borrow_mut() = self.0.take());
        }
    }
    let _restore = Restore(before);
    body()
}

/// Tells this thread's [`with_row_progress`] hook, if any, that `rows` rows were combined.
fn report_rows(rows: usize) {
    // Cloned out first: the hook may itself stream rows without a double borrow.
    let hook = ROW_PROGRESS.with(|p| p.borrow().clone());
    if let Some(hook) = hook {
        hook(rows);
    }
}

type Fill<'a> = Box<dyn Fn(usize, usize, &mut [f64]) + Sync + 'a>;

/// Where the rows come from: a recipe, a matrix already in memory (viewed, never copied), or
/// a recipe's rows computed once and kept ([`Rows::cached`], row-major).
enum Source<'a> {
    Fill(Fill<'a>),
    Stored(MatRef<'a, f64>),
    Owned(Vec<f64>),
}

/// An `N×dim` matrix available chunk by chunk.
pub struct Rows<'a> {
    /// Columns.
    pub dim: usize,
    /// Rows N.
    pub len: usize,
    source: Source<'a>,
}

/// A reusable chunk buffer and the view of one chunk of `rows` in it.
fn chunk<'b>(
    rows: &'b Rows<'_>,
    start: usize,
    count: usize,
    buf: &'b mut Vec<f64>,
) -> MatRef<'b, f64> {
    match &rows.source {
        Source::Stored(m) => m.subrows(start, count),
        Source::Owned(v) => MatRef::from_row_major_slice(
            &v[start * rows.dim..(start + count) * rows.dim],
            count,
            rows.dim,
        ),
        Source::Fill(fill) => {
            buf.resize(CHUNK * rows.dim, 0.0);
            let slice = &mut buf[..count * rows.dim];
            fill(start, count, slice);
            MatRef::from_row_major_slice(slice, count, rows.dim)
        }
    }
}

impl<'a> Rows<'a> {
    /// Rows from a closure filling rows `start..start+count` row-major into the slice.
    pub fn from_chunks(
        dim: usize,
        len: usize,
        fill: impl Fn(usize, usize, &mut [f64]) + Sync + 'a,
    ) -> Self {
        Rows {
            dim,
            len,
            source: Source::Fill(Box::new(fill)),
        }
    }

    /// Rows from a closure filling one row `t` into the slice.
    pub fn from_fn(dim: usize, len: usize, row: impl Fn(usize, &mut [f64]) + Sync + 'a) -> Self {
        Self::from_chunks(dim, len, move |start, count, out| {
            for (i, chunk) in out.chunks_exact_mut(dim).take(count).enumerate() {
                row(start + i, chunk);
            }
        })
    }

    /// The rows of a stored matrix (viewed in place).
    pub fn of(m: &'a Mat<f64>) -> Self {
        Rows {
            dim: m.ncols(),
            len: m.nrows(),
            source: Source::Stored(m.as_ref()),
        }
    }

    /// The rows of a row-major `N×dim` slice (viewed in place).
    pub fn of_row_major(data: &'a [f64], dim: usize) -> Self {
        let len = data.len() / dim.max(1);
        Rows {
            dim,
            len,
            source: Source::Stored(MatRef::from_row_major_slice(data, len, dim)),
        }
    }

    /// Number of chunks.
    fn chunks(&self) -> usize {
        self.len.div_ceil(CHUNK)
    }

    /// First row and row count of chunk `i`.
    fn span(&self, i: usize) -> (usize, usize) {
        let start = i * CHUNK;
        (start, CHUNK.min(self.len - start))
    }

    /// `work(start, chunk, input)` for every chunk of at most [`CHUNK`] rows on up to
    /// [`parallel::jobs`] threads, with `input = prepare(start, count)` drawn on the calling
    /// thread in chunk order, and `combine(start, result)` called there in chunk order.
    pub fn map_chunks_with<I: Send, R: Send>(
        &self,
        mut prepare: impl FnMut(usize, usize) -> I,
        work: impl Fn(usize, MatRef<'_, f64>, I) -> R + Sync,
        mut combine: impl FnMut(usize, R),
    ) {
        parallel::ordered(
            self.chunks(),
            |i| {
                let (start, count) = self.span(i);
                prepare(start, count)
            },
            |buf: &mut Vec<f64>, i, input| {
                let (start, count) = self.span(i);
                work(start, chunk(self, start, count, buf), input)
            },
            |i, r| {
                combine(i * CHUNK, r);
                report_rows(self.span(i).1);
            },
        );
    }

    /// [`Rows::map_chunks_with`] without inputs.
    pub fn map_chunks<R: Send>(
        &self,
        work: impl Fn(usize, MatRef<'_, f64>) -> R + Sync,
        combine: impl FnMut(usize, R),
    ) {
        self.map_chunks_with(|_, _| (), |start, c, ()| work(start, c), combine);
    }

    /// [`Rows::map_chunks`] over `self` and `other` in lockstep (the same rows of each).
    pub fn zip_map_chunks<R: Send>(
        &self,
        other: &Rows<'_>,
        work: impl Fn(usize, MatRef<'_, f64>, MatRef<'_, f64>) -> R + Sync,
        mut combine: impl FnMut(usize, R),
    ) {
        assert_eq!(self.len, other.len, "zip_map_chunks: row counts differ");
        parallel::ordered(
            self.chunks(),
            |_| (),
            |bufs: &mut (Vec<f64>, Vec<f64>), i, ()| {
                let (start, count) = self.span(i);
                let a = chunk(self, start, count, &mut bufs.0);
                work(start, a, chunk(other, start, count, &mut bufs.1))
            },
            |i, r| {
                combine(i * CHUNK, r);
                report_rows(self.span(i).1);
            },
        );
    }

    /// The rows computed once and kept in memory when they take at most `max_bytes`, so that
    /// an algorithm of several passes (the randomised SVD makes 5) does not recompute them
    /// on each; larger ones stay a recipe (memory bounded, time repeated).
    pub fn cached(self, max_bytes: usize) -> Rows<'a> {
        let small = self.len.saturating_mul(self.dim).saturating_mul(8) <= max_bytes;
        if !small || !matches!(self.source, Source::Fill(_)) {
            return self;
        }
        Rows {
            source: Source::Owned(self.collect_row_major()),
            dim: self.dim,
            len: self.len,
        }
    }

    /// Materialises the rows as one row-major `N×dim` vector (a recipe fills each chunk of
    /// it in place).
    pub fn collect_row_major(&self) -> Vec<f64> {
        let mut v = vec![0.0; self.len * self.dim];
        // No slices at all when dim = 0: nothing to write.
        let mut slices = v.chunks_mut((CHUNK * self.dim).max(1));
        parallel::ordered(
            self.chunks(),
            |_| slices.next(),
            |_: &mut (), i, out| {
                let (Some(out), (start, count)) = (out, self.span(i)) else {
                    return;
                };
                match &self.source {
                    Source::Fill(fill) => fill(start, count, out),
                    Source::Owned(v) => {
                        out.copy_from_slice(&v[start * self.dim..(start + count) * self.dim])
                    }
                    Source::Stored(m) => {
                        for (r, row) in out.chunks_exact_mut(self.dim).enumerate() {
                            for (j, x) in row.iter_mut().enumerate() {
                                *x = m[(start + r, j)];
                            }
                        }
                    }
                }
            },
            |i, ()| report_rows(self.span(i).1),
        );
        v
    }

    /// Materialises the whole matrix (for small ones and tests).
    pub fn collect(&self) -> Mat<f64> {
        let mut m = Mat::zeros(self.len, self.dim);
        self.map_chunks(
            |_, c| c.to_owned(),
            |start, c| m.as_mut().subrows_mut(start, c.nrows()).copy_from(&c),
        );
        m
    }

    /// `self · W` for a `dim×m` matrix `W`, stored (`N×m`, for small `m`).
    pub fn times(&self, w: MatRef<'_, f64>) -> Mat<f64> {
        let mut out = Mat::zeros(self.len, w.ncols());
        self.map_chunks(
            |_, c| c * w,
            |start, prod| {
                out.as_mut()
                    .subrows_mut(start, prod.nrows())
                    .copy_from(&prod)
            },
        );
        out
    }
}

/// Row-major copy of a faer matrix.
pub fn row_major(m: &Mat<f64>) -> Vec<f64> {
    (0..m.nrows())
        .flat_map(|i| (0..m.ncols()).map(move |j| m[(i, j)]))
        .collect()
}

/// Row `t` of a stored matrix as a `Vec` (columns are not contiguous in faer's layout).
pub fn row_of(m: &Mat<f64>, t: usize) -> Vec<f64> {
    (0..m.ncols()).map(|j| m[(t, j)]).collect()
}

/// `out = a ⊗ b` (second factor fastest: `out[i·len(b)+j] = a_i·b_j`).
pub fn kron_into(a: &[f64], b: &[f64], out: &mut [f64]) {
    for (i, &ai) in a.iter().enumerate() {
        for (j, &bj) in b.iter().enumerate() {
            out[i * b.len() + j] = ai * bj;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every combined chunk reports its rows to the hook of the thread that started the pass,
    /// on any number of threads; outside the hook nothing is counted.
    #[test]
    fn a_pass_reports_its_rows_to_the_hook() {
        let rows = Rows::from_fn(3, 700, |t, out| out.fill(t as f64));
        let seen = std::rc::Rc::new(std::cell::Cell::new(0usize));
        let count = seen.clone();
        let total = with_row_progress(
            move |n| count.set(count.get() + n),
            || {
                crate::parallel::with_jobs(3, || {
                    let mut total = 0.0;
                    rows.map_chunks(|_, c| c.col(0).sum(), |_, s| total += s);
                    total
                })
            },
        );
        assert_eq!(total, (0..700).sum::<usize>() as f64);
        assert_eq!(seen.get(), 700);
        rows.map_chunks(|_, _| (), |_, ()| {});
        assert_eq!(seen.get(), 700);
        let v = with_row_progress(|n| assert!(n <= CHUNK), || rows.collect_row_major());
        assert_eq!(v.len(), 2100);
    }
}
