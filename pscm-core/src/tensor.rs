//! [`Tensor`]: a row-major matrix read in place from wherever it is stored — host `f64`
//! memory, or little-endian bytes in flash as `f32`, or `i16`/`i8` with one symmetric scale
//! per row (`W[r, c] = q[r, c]·scale_r`), or regenerated on the fly from the portable
//! generator (random Fourier frequencies: `W[r, c] = n(seed, stream, r·cols + c)/σ`).
//! Index arithmetic saturates, so even an unvalidated tensor cannot make a read panic.
//!
//! Every kernel works a whole row at a time (`y += a·W[r, :]`, `W[r, c0..]·x`), so a quantised
//! row costs one scale multiply, and the storage kind is matched once per row, not per element.
//! Reads are bounds-checked slices: a tensor inconsistent with its bytes reads short, never panics;
//! [`Tensor::validate`] rejects such tensors at load.

use crate::rng::standard_normal;
use crate::{Error, Real};

/// Where a tensor's elements live and how they are encoded.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Storage<'a> {
    /// Host memory, `f64` (the reference).
    F64(&'a [f64]),
    /// Little-endian `f32` bytes.
    F32(&'a [u8]),
    /// Little-endian `i16` bytes and one little-endian `f32` scale per row.
    I16 {
        /// `rows·cols` values, 2 bytes each.
        data: &'a [u8],
        /// `rows` scales, 4 bytes each.
        scales: &'a [u8],
    },
    /// `i8` bytes and one little-endian `f32` scale per row.
    I8 {
        /// `rows·cols` values, 1 byte each.
        data: &'a [u8],
        /// `rows` scales, 4 bytes each.
        scales: &'a [u8],
    },
    /// Regenerated: element `i` is `standard_normal(seed, stream, i)/σ`, computed in f64
    /// exactly as the trainer computes it.
    Normal {
        /// Model seed.
        seed: u64,
        /// Stream of this feature map.
        stream: u64,
        /// Kernel bandwidth σ.
        sigma: f64,
    },
}

/// A `rows×cols` row-major matrix (a vector is `n×1`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Tensor<'a> {
    /// The elements.
    pub storage: Storage<'a>,
    /// Rows.
    pub rows: usize,
    /// Columns.
    pub cols: usize,
}

#[inline]
fn f32_at(bytes: &[u8], i: usize) -> f32 {
    let at = i.saturating_mul(4);
    match bytes.get(at..at.saturating_add(4)) {
        Some(b) => f32::from_le_bytes([b[0], b[1], b[2], b[3]]),
        None => 0.0,
    }
}

impl<'a> Tensor<'a> {
    /// A host `f64` matrix.
    pub const fn f64(data: &'a [f64], rows: usize, cols: usize) -> Self {
        Tensor {
            storage: Storage::F64(data),
            rows,
            cols,
        }
    }

    /// A host `f64` vector (`n×1`).
    pub const fn vector(data: &'a [f64]) -> Self {
        Tensor {
            storage: Storage::F64(data),
            rows: data.len(),
            cols: 1,
        }
    }

    /// Number of elements.
    pub const fn len(&self) -> usize {
        self.rows.saturating_mul(self.cols)
    }

    /// True when the tensor has no element.
    pub const fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Bytes the tensor occupies where it is stored (0 when regenerated).
    pub fn stored_bytes(&self) -> usize {
        match self.storage {
            Storage::F64(d) => 8 * d.len(),
            Storage::F32(d) => d.len(),
            Storage::I16 { data, scales } | Storage::I8 { data, scales } => {
                data.len() + scales.len()
            }
            Storage::Normal { .. } => 0,
        }
    }

    /// Checks that the storage holds exactly `rows×cols` elements (and `rows` scales).
    pub fn validate(&self, name: &'static str) -> Result<(), Error> {
        let n = self.len();
        let check = |found: usize, expected: usize| {
            if found == expected {
                Ok(())
            } else {
                Err(Error::Dimension {
                    tensor: name,
                    expected,
                    found,
                })
            }
        };
        match self.storage {
            Storage::F64(d) => check(d.len(), n),
            Storage::F32(d) => check(d.len(), n.saturating_mul(4)),
            Storage::I16 { data, scales } => {
                check(data.len(), n.saturating_mul(2))?;
                check(scales.len(), self.rows.saturating_mul(4))
            }
            Storage::I8 { data, scales } => {
                check(data.len(), n)?;
                check(scales.len(), self.rows.saturating_mul(4))
            }
            Storage::Normal { sigma, .. } => {
                if sigma.is_finite() && sigma > 0.0 {
                    Ok(())
                } else {
                    Err(Error::InvalidParameter { name })
                }
            }
        }
    }

    /// Checks that every stored float (elements of f64/f32 tensors, the row scales of i16/i8
    /// ones) is finite; the error names the tensor and the first bad element. Integers are
    /// always finite, and a regenerated tensor's σ is checked by [`Tensor::validate`].
    pub fn check_finite(&self, name: &'static str) -> Result<(), Error> {
        let bad = |index| {
            Err(Error::NonFiniteParameter {
                tensor: name,
                index,
            })
        };
        match self.storage {
            Storage::F64(d) => match d.iter().position(|x| !x.is_finite()) {
                Some(i) => bad(i),
                None => Ok(()),
            },
            Storage::F32(d) => match (0..d.len() / 4).position(|i| !f32_at(d, i).is_finite()) {
                Some(i) => bad(i),
                None => Ok(()),
            },
            Storage::I16 { scales, .. } | Storage::I8 { scales, .. } => {
                match (0..scales.len() / 4).position(|i| !f32_at(scales, i).is_finite()) {
                    // A scale multiplies a whole row: report the row's first element.
                    Some(r) => bad(r.saturating_mul(self.cols)),
                    None => Ok(()),
                }
            }
            Storage::Normal { .. } => Ok(()),
        }
    }

    /// Checks the shape against what the model's dimensions require, then the storage.
    pub fn expect(&self, name: &'static str, rows: usize, cols: usize) -> Result<(), Error> {
        if self.rows != rows || self.cols != cols {
            return Err(Error::Dimension {
                tensor: name,
                expected: rows.saturating_mul(cols),
                found: self.len(),
            });
        }
        self.validate(name)?;
        self.check_finite(name)
    }

    /// Element `i` of the row-major layout.
    #[inline]
    pub fn get<S: Real>(&self, i: usize) -> S {
        match self.storage {
            Storage::F64(d) => S::from_f64(d.get(i).copied().unwrap_or(0.0)),
            Storage::F32(d) => S::from_f32(f32_at(d, i)),
            Storage::I16 { data, scales } => {
                let q = data
                    .get(i.saturating_mul(2)..i.saturating_mul(2).saturating_add(2))
                    .map(|b| i16::from_le_bytes([b[0], b[1]]))
                    .unwrap_or(0);
                S::from_f32(q as f32) * S::from_f32(f32_at(scales, i / self.cols.max(1)))
            }
            Storage::I8 { data, scales } => {
                let q = data.get(i).map(|&b| b as i8).unwrap_or(0);
                S::from_f32(q as f32) * S::from_f32(f32_at(scales, i / self.cols.max(1)))
            }
            Storage::Normal {
                seed,
                stream,
                sigma,
            } => S::from_f64(standard_normal(seed, stream, i as u64) / sigma),
        }
    }

    /// `y[c] += a·W[r, c]` for `c < min(cols, y.len())`.
    #[inline]
    pub fn axpy_row<S: Real>(&self, r: usize, a: S, y: &mut [S]) {
        let (start, cols) = (r.saturating_mul(self.cols), self.cols);
        let end = start.saturating_add(cols);
        match self.storage {
            Storage::F64(d) => {
                for (yc, &w) in y.iter_mut().zip(d.get(start..end).unwrap_or(&[])) {
                    *yc += a * S::from_f64(w);
                }
            }
            Storage::F32(d) => {
                let row = d
                    .get(start.saturating_mul(4)..end.saturating_mul(4))
                    .unwrap_or(&[]);
                for (yc, b) in y.iter_mut().zip(row.chunks_exact(4)) {
                    *yc += a * S::from_f32(f32::from_le_bytes([b[0], b[1], b[2], b[3]]));
                }
            }
            Storage::I16 { data, scales } => {
                let f = a * S::from_f32(f32_at(scales, r));
                let row = data
                    .get(start.saturating_mul(2)..end.saturating_mul(2))
                    .unwrap_or(&[]);
                for (yc, b) in y.iter_mut().zip(row.chunks_exact(2)) {
                    *yc += f * S::from_f32(i16::from_le_bytes([b[0], b[1]]) as f32);
                }
            }
            Storage::I8 { data, scales } => {
                let f = a * S::from_f32(f32_at(scales, r));
                for (yc, &b) in y.iter_mut().zip(data.get(start..end).unwrap_or(&[])) {
                    *yc += f * S::from_f32(b as i8 as f32);
                }
            }
            Storage::Normal { .. } => {
                for (c, yc) in y.iter_mut().take(cols).enumerate() {
                    *yc += a * self.get::<S>(start.saturating_add(c));
                }
            }
        }
    }

    /// `Σ_c W[r, c0 + c]·x[c]` for `c < x.len()` (and within the row).
    #[inline]
    pub fn dot_row<S: Real>(&self, r: usize, c0: usize, x: &[S]) -> S {
        let start = r.saturating_mul(self.cols).saturating_add(c0);
        let n = x.len().min(self.cols.saturating_sub(c0));
        let end = start.saturating_add(n);
        let mut acc = S::ZERO;
        match self.storage {
            Storage::F64(d) => {
                for (&xc, &w) in x.iter().zip(d.get(start..end).unwrap_or(&[])) {
                    acc += xc * S::from_f64(w);
                }
            }
            Storage::F32(d) => {
                let row = d
                    .get(start.saturating_mul(4)..end.saturating_mul(4))
                    .unwrap_or(&[]);
                for (&xc, b) in x.iter().zip(row.chunks_exact(4)) {
                    acc += xc * S::from_f32(f32::from_le_bytes([b[0], b[1], b[2], b[3]]));
                }
            }
            Storage::I16 { data, scales } => {
                let row = data
                    .get(start.saturating_mul(2)..end.saturating_mul(2))
                    .unwrap_or(&[]);
                for (&xc, b) in x.iter().zip(row.chunks_exact(2)) {
                    acc += xc * S::from_f32(i16::from_le_bytes([b[0], b[1]]) as f32);
                }
                acc *= S::from_f32(f32_at(scales, r));
            }
            Storage::I8 { data, scales } => {
                for (&xc, &b) in x.iter().zip(data.get(start..end).unwrap_or(&[])) {
                    acc += xc * S::from_f32(b as i8 as f32);
                }
                acc *= S::from_f32(f32_at(scales, r));
            }
            Storage::Normal { .. } => {
                for (c, &xc) in x.iter().take(n).enumerate() {
                    acc += xc * self.get::<S>(start.saturating_add(c));
                }
            }
        }
        acc
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_storage_reads_the_same_matrix() {
        // W = [[1, −2, 3], [0.5, 0, −1]]
        let w = [1.0, -2.0, 3.0, 0.5, 0.0, -1.0];
        let f32b: [u8; 24] = {
            let mut b = [0u8; 24];
            for (i, v) in w.iter().enumerate() {
                b[4 * i..4 * i + 4].copy_from_slice(&(*v as f32).to_le_bytes());
            }
            b
        };
        // i16 with scales 3/32767 and 1/32767: q = round(w/scale)
        let scales_v = [3.0f32 / 32767.0, 1.0 / 32767.0];
        let mut i16b = [0u8; 12];
        let mut i8b = [0u8; 6];
        let mut sc16 = [0u8; 8];
        let mut sc8 = [0u8; 8];
        let scales8 = [3.0f32 / 127.0, 1.0 / 127.0];
        for r in 0..2 {
            sc16[4 * r..4 * r + 4].copy_from_slice(&scales_v[r].to_le_bytes());
            sc8[4 * r..4 * r + 4].copy_from_slice(&scales8[r].to_le_bytes());
            for c in 0..3 {
                let i = r * 3 + c;
                let q = libm::round(w[i] / scales_v[r] as f64) as i16;
                i16b[2 * i..2 * i + 2].copy_from_slice(&q.to_le_bytes());
                i8b[i] = libm::round(w[i] / scales8[r] as f64) as i8 as u8;
            }
        }
        let tensors = [
            (Tensor::f64(&w, 2, 3), 0.0),
            (
                Tensor {
                    storage: Storage::F32(&f32b),
                    rows: 2,
                    cols: 3,
                },
                1e-7,
            ),
            (
                Tensor {
                    storage: Storage::I16 {
                        data: &i16b,
                        scales: &sc16,
                    },
                    rows: 2,
                    cols: 3,
                },
                1e-4,
            ),
            (
                Tensor {
                    storage: Storage::I8 {
                        data: &i8b,
                        scales: &sc8,
                    },
                    rows: 2,
                    cols: 3,
                },
                2e-2,
            ),
        ];
        for (t, tol) in tensors {
            t.validate("w").unwrap();
            for i in 0..6 {
                assert!((t.get::<f64>(i) - w[i]).abs() <= tol, "{:?} {i}", t.storage);
            }
            let mut y = [0.0f64; 3];
            t.axpy_row(1, 2.0, &mut y);
            assert!((y[0] - 1.0).abs() <= 2.0 * tol && (y[2] + 2.0).abs() <= 2.0 * tol);
            let d = t.dot_row(0, 1, &[1.0f64, 1.0]);
            assert!((d - 1.0).abs() <= 2.0 * tol, "{d}");
        }
    }

    #[test]
    fn validation_names_the_tensor_and_reads_never_panic() {
        let short = [0u8; 5];
        let t = Tensor {
            storage: Storage::F32(&short),
            rows: 2,
            cols: 3,
        };
        assert_eq!(
            t.validate("u_st"),
            Err(Error::Dimension {
                tensor: "u_st",
                expected: 24,
                found: 5
            })
        );
        let mut y = [0.0f32; 3];
        t.axpy_row(5, 1.0, &mut y);
        assert_eq!(t.dot_row(9, 2, &[1.0f32; 4]), 0.0);
        assert_eq!(t.get::<f32>(100), 0.0);
    }
}
