//! [`Rows`]: a matrix of N samples produced chunk by chunk, never stored whole.
//!
//! Random Fourier features are `N×2D` and tensor features `N×p²`; at 64× the synthetic
//! training set these would be gigabytes. Every consumer (randomised SVD, ridge regression)
//! needs only running sums over rows, so a feature matrix is a recipe that fills a chunk of
//! rows on demand: memory stays `O(chunk·dim)`, time `O(N)`.

use faer::{Mat, MatRef};

/// Rows per chunk.
pub const CHUNK: usize = 256;

type Fill<'a> = Box<dyn Fn(usize, usize, &mut [f64]) + 'a>;

/// Where the rows come from: a recipe, or a matrix already in memory (viewed, never copied).
enum Source<'a> {
    Fill(Fill<'a>),
    Stored(MatRef<'a, f64>),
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
        fill: impl Fn(usize, usize, &mut [f64]) + 'a,
    ) -> Self {
        Rows {
            dim,
            len,
            source: Source::Fill(Box::new(fill)),
        }
    }

    /// Rows from a closure filling one row `t` into the slice.
    pub fn from_fn(dim: usize, len: usize, row: impl Fn(usize, &mut [f64]) + 'a) -> Self {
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

    /// Materialises the rows as one row-major `N×dim` vector.
    pub fn collect_row_major(&self) -> Vec<f64> {
        let mut v = vec![0.0; self.len * self.dim];
        let mut buf = Vec::new();
        let mut start = 0;
        while start < self.len {
            let count = CHUNK.min(self.len - start);
            let c = chunk(self, start, count, &mut buf);
            for i in 0..count {
                for j in 0..self.dim {
                    v[(start + i) * self.dim + j] = c[(i, j)];
                }
            }
            start += count;
        }
        v
    }

    /// Calls `visit(start, chunk)` for consecutive chunks of at most [`CHUNK`] rows.
    pub fn for_each_chunk(&self, mut visit: impl FnMut(usize, MatRef<'_, f64>)) {
        let mut buf = Vec::new();
        let mut start = 0;
        while start < self.len {
            let count = CHUNK.min(self.len - start);
            visit(start, chunk(self, start, count, &mut buf));
            start += count;
        }
    }

    /// Calls `visit(start, chunk_of_self, chunk_of_other)` over both sources in lockstep.
    pub fn zip_chunks(
        &self,
        other: &Rows<'_>,
        mut visit: impl FnMut(usize, MatRef<'_, f64>, MatRef<'_, f64>),
    ) {
        assert_eq!(self.len, other.len, "zip_chunks: row counts differ");
        let (mut a, mut b) = (Vec::new(), Vec::new());
        let mut start = 0;
        while start < self.len {
            let count = CHUNK.min(self.len - start);
            visit(
                start,
                chunk(self, start, count, &mut a),
                chunk(other, start, count, &mut b),
            );
            start += count;
        }
    }

    /// Materialises the whole matrix (for small ones and tests).
    pub fn collect(&self) -> Mat<f64> {
        let mut m = Mat::zeros(self.len, self.dim);
        self.for_each_chunk(|start, c| m.as_mut().subrows_mut(start, c.nrows()).copy_from(c));
        m
    }

    /// `self · W` for a `dim×m` matrix `W`, stored (`N×m`, for small `m`).
    pub fn times(&self, w: MatRef<'_, f64>) -> Mat<f64> {
        let mut out = Mat::zeros(self.len, w.ncols());
        self.for_each_chunk(|start, c| {
            let prod = c * w;
            out.as_mut().subrows_mut(start, c.nrows()).copy_from(&prod);
        });
        out
    }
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
