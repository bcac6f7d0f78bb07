//! The GRU forecaster's network and loss: its shape and parameter blocks, the filtering
//! chain and the rollout of each window, every window's forecasts without tapes, and the
//! protocol's loss with its gradient through every rollout into the filter (back-propagation
//! through time over [`crate::gru::GruCell`]).

use crate::fit::windows::Standardizer;
use crate::gru::{CellTape as Tape, GruCell, axpy, dot};

/// Architecture of one GRU: hidden h, input i = d_o + d_a, output o = d_o, and whether the
/// readout adds the observation the cell was fed (`ô = x_o + V h' + v`, predicting the change).
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) struct Shape {
    pub(super) h: usize,
    pub(super) i: usize,
    pub(super) o: usize,
    pub(super) residual: bool,
}

impl Shape {
    /// The cell: input i, hidden h.
    pub(super) fn cell(self) -> GruCell {
        GruCell {
            n_in: self.i,
            hidden: self.h,
        }
    }

    /// Parameters: the cell's (W, U, b, b_hn in [`GruCell`]'s layout), then V (o×h), v (o).
    pub(super) fn len(self) -> usize {
        self.cell().len() + self.o * self.h + self.o
    }
}

/// The parameter blocks of a flat parameter (or gradient) vector: the cell's, and the
/// readout's V (row-major) and v.
pub(super) struct Blocks<T> {
    pub(super) cell: T,
    pub(super) v: T,
    pub(super) bv: T,
}

pub(super) fn blocks(p: &[f64], s: Shape) -> Blocks<&[f64]> {
    let (cell, rest) = p.split_at(s.cell().len());
    let (v, bv) = rest.split_at(s.o * s.h);
    Blocks { cell, v, bv }
}

pub(super) fn blocks_mut(p: &mut [f64], s: Shape) -> Blocks<&mut [f64]> {
    let (cell, rest) = p.split_at_mut(s.cell().len());
    let (v, bv) = rest.split_at_mut(s.o * s.h);
    Blocks { cell, v, bv }
}

/// One cell step from `h` on input `x`, with its tape.
pub(super) fn cell(p: &Blocks<&[f64]>, s: Shape, x: &[f64], h: &[f64]) -> Tape {
    s.cell().forward_tape(p.cell, x, h)
}

/// One cell step from `h` on input `x` into `out`, keeping nothing for a backward pass (the
/// bits of [`cell`]).
pub(super) fn cell_forward(p: &Blocks<&[f64]>, s: Shape, x: &[f64], h: &[f64], out: &mut [f64]) {
    s.cell().forward(p.cell, x, h, out);
}

/// [`readout`] from the cell input `x` and output `h` into `pred`.
pub(super) fn readout_into(p: &Blocks<&[f64]>, s: Shape, x: &[f64], h: &[f64], pred: &mut [f64]) {
    for c in 0..s.o {
        let base = if s.residual { x[c] } else { 0.0 };
        pred[c] = base + p.bv[c] + dot(&p.v[c * s.h..(c + 1) * s.h], h);
    }
}

/// Every window's forecasts without tapes: `visit(i, j, ô)` for the windows i of
/// [`windows`] and horizons j < k, the same values (bits) as [`rollout`] gives.
pub(super) fn forecast_windows(
    p: &Blocks<&[f64]>,
    s: Shape,
    seq: &Sequence,
    k: usize,
    burn_in: usize,
    visit: &mut dyn FnMut(usize, usize, &[f64]),
) {
    let (d_o, d_a) = (s.o, s.i - s.o);
    // The filter chain: x_t and h_{t+1} of every step.
    let mut xs = vec![0.0; seq.len * s.i];
    let mut hs = vec![0.0; (seq.len + 1) * s.h];
    for t in 0..seq.len {
        let x = &mut xs[t * s.i..(t + 1) * s.i];
        if t > 0 {
            x[..d_o].copy_from_slice(&seq.o[(t - 1) * d_o..t * d_o]);
        }
        x[d_o..].copy_from_slice(&seq.a[t * d_a..(t + 1) * d_a]);
        let (before, after) = hs.split_at_mut((t + 1) * s.h);
        cell_forward(p, s, x, &before[t * s.h..], &mut after[..s.h]);
    }
    let (mut x, mut pred) = (vec![0.0; s.i], vec![0.0; d_o]);
    let (mut h, mut h_next) = (vec![0.0; s.h], vec![0.0; s.h]);
    for i in windows(seq.len, k, burn_in) {
        h.copy_from_slice(&hs[(i + 1) * s.h..(i + 2) * s.h]);
        readout_into(p, s, &xs[i * s.i..(i + 1) * s.i], &h, &mut pred);
        visit(i, 0, &pred);
        for j in 1..k {
            x[..d_o].copy_from_slice(&pred);
            x[d_o..].copy_from_slice(&seq.a[(i + j) * d_a..(i + j + 1) * d_a]);
            cell_forward(p, s, &x, &h, &mut h_next);
            std::mem::swap(&mut h, &mut h_next);
            readout_into(p, s, &x, &h, &mut pred);
            visit(i, j, &pred);
        }
    }
}

/// Back-propagates `dout` (∂L/∂h') through one cell: accumulates the parameter gradient in
/// `g`, returns (∂L/∂h, ∂L/∂x) (∂L/∂x empty unless `want_dx`).
pub(super) fn cell_backward(
    p: &Blocks<&[f64]>,
    g: &mut Blocks<&mut [f64]>,
    s: Shape,
    t: &Tape,
    dout: &[f64],
    want_dx: bool,
) -> (Vec<f64>, Vec<f64>) {
    let mut dh = vec![0.0; s.h];
    let mut dx = vec![0.0; if want_dx { s.i } else { 0 }];
    let g_x = want_dx.then_some(&mut dx[..]);
    s.cell().backward(p.cell, t, dout, g.cell, &mut dh, g_x);
    (dh, dx)
}

/// `ô = V h' + v`, plus the fed observation `x_o` in residual mode; `t` is the tape of the
/// cell that produced h'.
pub(super) fn readout(p: &Blocks<&[f64]>, s: Shape, t: &Tape) -> Vec<f64> {
    (0..s.o)
        .map(|c| {
            let base = if s.residual { t.x[c] } else { 0.0 };
            base + p.bv[c] + dot(&p.v[c * s.h..(c + 1) * s.h], &t.out)
        })
        .collect()
}

/// A trajectory in standardised units with the loss weight of each coordinate.
pub(super) struct Sequence {
    pub(super) o: Vec<f64>,
    pub(super) a: Vec<f64>,
    pub(super) len: usize,
}

/// The main (filtering) chain over a sequence: tapes of every step.
pub(super) fn filter_chain(p: &Blocks<&[f64]>, s: Shape, seq: &Sequence) -> Vec<Tape> {
    let d_o = s.o;
    let d_a = s.i - s.o;
    let mut tapes: Vec<Tape> = Vec::with_capacity(seq.len);
    let mut x = vec![0.0; s.i];
    for t in 0..seq.len {
        if t > 0 {
            x[..d_o].copy_from_slice(&seq.o[(t - 1) * d_o..t * d_o]);
        }
        x[d_o..].copy_from_slice(&seq.a[t * d_a..(t + 1) * d_a]);
        let h = tapes
            .last()
            .map(|t| t.out.clone())
            .unwrap_or(vec![0.0; s.h]);
        tapes.push(cell(p, s, &x, &h));
    }
    tapes
}

/// The rollout of the window at i: forecasts of horizons 1..k and the tapes of horizons 2..k.
pub(super) fn rollout(
    p: &Blocks<&[f64]>,
    s: Shape,
    seq: &Sequence,
    chain: &[Tape],
    i: usize,
    k: usize,
) -> (Vec<Vec<f64>>, Vec<Tape>) {
    let d_a = s.i - s.o;
    let mut preds = vec![readout(p, s, &chain[i])];
    let mut tapes: Vec<Tape> = Vec::with_capacity(k.saturating_sub(1));
    for j in 1..k {
        let mut x = preds[j - 1].clone();
        x.extend_from_slice(&seq.a[(i + j) * d_a..(i + j + 1) * d_a]);
        let h = tapes
            .last()
            .map(|t| &t.out)
            .unwrap_or(&chain[i].out)
            .clone();
        let t = cell(p, s, &x, &h);
        preds.push(readout(p, s, &t));
        tapes.push(t);
    }
    (preds, tapes)
}

/// Windows of a sequence that carry loss.
pub(super) fn windows(len: usize, k: usize, burn_in: usize) -> std::ops::RangeInclusive<usize> {
    burn_in..=len.saturating_sub(k)
}

/// Sum of the weighted squared errors of one sequence and its gradient (added to `grad`).
/// `weight[c]` is the raw-unit scale² of coordinate c divided by the loss's normaliser.
pub(super) fn sequence_loss_grad(
    params: &[f64],
    s: Shape,
    seq: &Sequence,
    k: usize,
    burn_in: usize,
    weight: &[f64],
    grad: Option<&mut [f64]>,
) -> f64 {
    let p = blocks(params, s);
    let d_o = s.o;
    let mut loss = 0.0;
    let Some(grad) = grad else {
        forecast_windows(&p, s, seq, k, burn_in, &mut |i, j, pred| {
            for c in 0..d_o {
                loss += weight[c] * (pred[c] - seq.o[(i + j) * d_o + c]).powi(2);
            }
        });
        return loss;
    };
    let chain = filter_chain(&p, s, seq);
    let mut g = blocks_mut(grad, s);
    // ∂L/∂h_{t+1} of the filter chain, collected from the rollouts.
    let mut dchain = vec![vec![0.0; s.h]; seq.len];
    for i in windows(seq.len, k, burn_in) {
        let (preds, tapes) = rollout(&p, s, seq, &chain, i, k);
        // ∂L/∂ô_j: the error term, plus what feeding ô_j into step j+1 contributes.
        let mut dpred: Vec<Vec<f64>> = preds
            .iter()
            .enumerate()
            .map(|(j, pred)| {
                (0..d_o)
                    .map(|c| {
                        let e = pred[c] - seq.o[(i + j) * d_o + c];
                        loss += weight[c] * (e * e); // as the forward-only loss rounds it
                        2.0 * weight[c] * e
                    })
                    .collect()
            })
            .collect();
        let mut dh = vec![0.0; s.h];
        for j in (0..k).rev() {
            let h = if j == 0 {
                &chain[i].out
            } else {
                &tapes[j - 1].out
            };
            // ô_j = V h + v
            for c in 0..d_o {
                axpy(&mut g.v[c * s.h..(c + 1) * s.h], dpred[j][c], h);
                g.bv[c] += dpred[j][c];
                axpy(&mut dh, dpred[j][c], &p.v[c * s.h..(c + 1) * s.h]);
            }
            if j > 0 {
                let (dprev, dx) = cell_backward(&p, &mut g, s, &tapes[j - 1], &dh, true);
                axpy(&mut dpred[j - 1], 1.0, &dx[..d_o]);
                if s.residual {
                    // ô_j = ô_{j−1} + …: the skip path.
                    let skip = dpred[j].clone();
                    axpy(&mut dpred[j - 1], 1.0, &skip);
                }
                dh = dprev;
            }
        }
        axpy(&mut dchain[i], 1.0, &dh);
    }
    // The filter chain, backwards: h_{t+1} = cell(h_t, x_t).
    let mut carry = vec![0.0; s.h];
    for t in (0..seq.len).rev() {
        axpy(&mut carry, 1.0, &dchain[t]);
        let (dprev, _) = cell_backward(&p, &mut g, s, &chain[t], &carry, false);
        carry = dprev;
    }
    loss
}

/// Loss (and gradient when `grad` is given) over several sequences, on up to
/// [`crate::parallel::jobs`] threads; per-sequence results are summed in sequence order, so
/// the bits do not depend on the number of threads.
pub(super) fn batch_loss_grad(
    params: &[f64],
    s: Shape,
    seqs: &[&Sequence],
    k: usize,
    burn_in: usize,
    weight: &[f64],
    want_grad: bool,
) -> (f64, Vec<f64>) {
    let mut grad = vec![0.0; if want_grad { s.len() } else { 0 }];
    let mut loss = 0.0;
    crate::parallel::ordered(
        seqs.len(),
        |_| (),
        |_: &mut (), i, ()| {
            let mut g = vec![0.0; if want_grad { s.len() } else { 0 }];
            let l = sequence_loss_grad(
                params,
                s,
                seqs[i],
                k,
                burn_in,
                weight,
                want_grad.then_some(&mut g[..]),
            );
            (l, g)
        },
        |_, (l, g)| {
            loss += l;
            axpy(&mut grad, 1.0, &g);
        },
    );
    (loss, grad)
}

/// The loss weights of coordinates: scale² / (windows · k), so that the sum over a set is its
/// mean squared error in raw units, per horizon.
pub(super) fn loss_weights(
    std: &Standardizer,
    lens: impl Iterator<Item = usize>,
    k: usize,
    burn_in: usize,
) -> Vec<f64> {
    let windows: usize = lens.map(|len| windows(len, k, burn_in).count()).sum();
    let norm = (windows.max(1) * k) as f64;
    std.obs_scale.iter().map(|s| s * s / norm).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_sequence(rng: &mut ChaCha8Rng, len: usize, d_o: usize, d_a: usize) -> Sequence {
        Sequence {
            o: (0..len * d_o)
                .map(|_| rng.random_range(-1.0..1.0))
                .collect(),
            a: (0..len * d_a)
                .map(|_| rng.random_range(-1.0..1.0))
                .collect(),
            len,
        }
    }

    /// The hand-written reverse mode against central finite differences, per parameter block.
    #[test]
    fn gradient_matches_finite_differences() {
        for residual in [false, true] {
            gradient_check(Shape {
                h: 5,
                i: 3,
                o: 2,
                residual,
            });
        }
    }

    /// The forward-only forecasts (validation, evaluation) are the taped rollout's, bit for
    /// bit, and the loss without a gradient is the loss with one.
    #[test]
    fn forward_only_forecasts_are_the_rollout_bits() {
        for residual in [false, true] {
            let s = Shape {
                h: 5,
                i: 3,
                o: 2,
                residual,
            };
            let mut rng = ChaCha8Rng::seed_from_u64(5);
            let seq = random_sequence(&mut rng, 16, 2, 1);
            let params: Vec<f64> = (0..s.len()).map(|_| rng.random_range(-0.8..0.8)).collect();
            let p = blocks(&params, s);
            let chain = filter_chain(&p, s, &seq);
            let (k, burn_in) = (4, 3);
            let mut n = 0;
            forecast_windows(&p, s, &seq, k, burn_in, &mut |i, j, pred| {
                let (preds, _) = rollout(&p, s, &seq, &chain, i, k);
                assert_eq!(pred, &preds[j][..], "window {i}, horizon {j}");
                n += 1;
            });
            assert_eq!(n, windows(16, k, burn_in).count() * k);
            let weight = [0.7, 1.3];
            let mut grad = vec![0.0; s.len()];
            let with = sequence_loss_grad(&params, s, &seq, k, burn_in, &weight, Some(&mut grad));
            let without = sequence_loss_grad(&params, s, &seq, k, burn_in, &weight, None);
            assert_eq!(with.to_bits(), without.to_bits());
        }
    }

    fn gradient_check(s: Shape) {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let seq = random_sequence(&mut rng, 14, 2, 1);
        let params: Vec<f64> = (0..s.len()).map(|_| rng.random_range(-0.8..0.8)).collect();
        let (k, burn_in, weight) = (4, 2, [0.7, 1.3]);
        let mut grad = vec![0.0; s.len()];
        sequence_loss_grad(&params, s, &seq, k, burn_in, &weight, Some(&mut grad));
        let eps = 1e-6;
        let numeric: Vec<f64> = (0..s.len())
            .map(|j| {
                let mut p = params.clone();
                p[j] += eps;
                let up = sequence_loss_grad(&p, s, &seq, k, burn_in, &weight, None);
                p[j] -= 2.0 * eps;
                let down = sequence_loss_grad(&p, s, &seq, k, burn_in, &weight, None);
                (up - down) / (2.0 * eps)
            })
            .collect();
        let names = ["cell", "V", "v"];
        let a = blocks(&grad, s);
        let n = blocks(&numeric, s);
        for (name, (ga, gn)) in names
            .iter()
            .zip([(a.cell, n.cell), (a.v, n.v), (a.bv, n.bv)])
        {
            let diff = ga.iter().zip(gn).map(|(x, y)| (x - y).powi(2)).sum::<f64>();
            let norm = gn.iter().map(|y| y * y).sum::<f64>();
            let rel = (diff / norm.max(1e-30)).sqrt();
            assert!(
                rel < 1e-6,
                "block {name} (residual {}): relative error {rel:.2e}",
                s.residual
            );
        }
    }
}
