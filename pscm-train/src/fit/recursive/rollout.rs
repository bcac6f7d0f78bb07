//! The recursive path refined through its rollout: the one-step map's output weights moved
//! from the ridge solution to lower the error of the forecasts it feeds back to itself.
//!
//! The ridge fit of [`super::fit`] minimises the *one-step* error (the equation error): every
//! row's history is the data's. The forecast rolls the step out over the horizon, each step's
//! history holding the forecasts before it, so the errors of one step become the inputs of the
//! next (the simulation error). This stage minimises that one over the training windows,
//!
//! `L(θ) = (1/N) Σ_t Σ_{j<k} Σ_c (ô_{t+j,c}(θ) − o_{t+j,c})²` (original units),
//!
//! `θ = [U_r ; W_1]` (`(2D + n + 1) × d_o`; the step is `Δz_j = θᵀ[z_r(x_j) ; x_j ; 1]`, the
//! rows of the ridge's design, `features` of the parent module), with the rollout exactly as the core runs
//! it ([`pscm_core::linear`]): `ô` clamped to the training range, the history fed the forecast
//! clamped to its widened range. The gradient is reverse mode through the k steps of each
//! window: at step j (last first), with `ḡ` the adjoint of the history's newest observation
//! from the steps after it,
//!
//! `ℓ̄_c = 2(ô_c − o_c)·[ô unclamped] + ḡ_c·s⁻¹_c·[fed unclamped]` (the level's adjoint, s⁻¹
//! the inverse scale of z(o)), `Δz̄_c = ℓ̄_c·s_c`, `θ̄ += f_j Δz̄ᵀ`, `f̄ = θΔz̄`,
//! `x̄ = f̄_lin + diag(inv_r)·Ωᵀū`, `ū_i = −f_{D+i}·f̄_i + f_i·f̄_{D+i}` (f_i = D^{−1/2}cos u_i,
//! f_{D+i} = D^{−1/2}sin u_i), and `x̄` back through the form's rewrite onto the history.
//! A control-affine step's row holds `w_l·φ_i` for each multiplier (the regressor's actions,
//! data that θ does not move): `φ̄_i = Σ_l w_l·f̄_{i(1+m)+l}` (w_0 = 1) takes `f̄_i`'s place.
//! The frequencies stay the seed's (so `export --regenerate-features` holds), and the blob's
//! format is unchanged: the device runs the refined θ as it ran the ridge's.
//!
//! Adam over mini-batches of windows, a running average of θ scored on the stopping
//! trajectories after each epoch, the step halved after [`PATIENCE`] epochs without a new
//! best, and the best average kept ([`crate::optim`]). Each batch's
//! gradient is a sum over pieces of [`PIECE`] windows taken in order, so the same seed gives
//! the same bits on any number of threads.

use super::{Fitted, Layout, Setup, features};
use crate::data::Trajectory;
use crate::fit::config::BURN_IN;
use crate::fit::linear::{Shape, regressors};
use crate::optim::{Optimizer, Schedule, Stepper, Verdict};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Windows a mini-batch holds.
pub const BATCH: usize = 64;

/// Windows of one piece of a batch's gradient (the unit of the threads' work).
pub const PIECE: usize = 8;

/// Adam's initial step: θ's entries move by about this much per step at first (the
/// swimmer's rollout error rose threefold in the first epoch at 1e-3, 1.5× at 2e-4).
pub const LEARNING_RATE: f64 = 1e-4;

/// Weight β of the running average of θ that is scored and kept (Polyak averaging): the
/// swimmer's stopping error moved by ±15 % from epoch to epoch at a fixed step without it,
/// by ±2 % with it.
pub const AVERAGE: f64 = 0.95;

/// Epochs without a new best stopping error before the step is halved.
pub const PATIENCE: usize = 3;

/// Halvings after which the refinement stops.
pub const MAX_HALVINGS: usize = 4;

/// Seed stream of the batches' order.
const ORDER_STREAM: u64 = 0x524f_4c4c;

/// What the refinement did: epochs run and the rollout's error (the loss `L` above, original
/// units) before and after, on the training and on the stopping trajectories.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Refined {
    /// Epochs run (the best θ is of epoch `best_epoch`; 0: the ridge's was kept).
    pub epochs: usize,
    /// Epoch of the θ kept.
    pub best_epoch: usize,
    /// Training error before.
    pub train_before: f64,
    /// Training error of the θ kept.
    pub train_after: f64,
    /// Stopping error before.
    pub stop_before: f64,
    /// Stopping error of the θ kept.
    pub stop_after: f64,
}

/// The rollout of a fitted path with its units as plain vectors (the core's `PathUnits`),
/// and the windows it is scored on.
struct Rollout<'a> {
    s: &'a Setup<'a>,
    f: &'a Fitted,
    /// Lower and upper clamp of an observation (the training range).
    lo: &'a [f64],
    hi: &'a [f64],
}

/// One window's intermediates, kept for the reverse sweep (reused across windows).
#[derive(Default)]
struct Tape {
    /// The design row `f_j = [z_r(x_j) ; x_j' ; 1]` of each step (`k × width`).
    feat: Vec<f64>,
    /// The regressor `x_j` in the path's form of each step (`k × n`).
    xs: Vec<f64>,
    /// `2(ô − o)` where `ô` is unclamped, else 0 (`k × d_o`).
    out_adj: Vec<f64>,
    /// Whether the history took the level unclamped (`k × d_o`).
    fed_free: Vec<bool>,
    r: Vec<f64>,
    x: Vec<f64>,
    ar: Vec<f64>,
    arj: Vec<f64>,
    dfeat: Vec<f64>,
    dx: Vec<f64>,
}

impl Rollout<'_> {
    fn n_hist(&self) -> usize {
        self.s.lags * (self.s.d_o + self.s.d_a)
    }

    fn n(&self) -> usize {
        self.n_hist() + self.s.d_a
    }

    fn layout(&self) -> Layout {
        Layout::of(self.s, self.f.affine)
    }

    fn width(&self) -> usize {
        self.layout().width(self.f.map.num_freqs)
    }

    /// `θ = [U_r ; W_1]` of the path, row-major `width × d_o`.
    fn theta(&self) -> Vec<f64> {
        let mut t = self.f.map.proj.clone();
        t.extend_from_slice(&self.f.w);
        t
    }

    /// The windows of `trajs` the loss is over: `(trajectory, t)`, t ≥ max(L, burn-in),
    /// t + k ≤ T.
    fn windows(&self, trajs: &[&Trajectory]) -> Vec<(usize, usize)> {
        let (d_o, k) = (self.s.d_o, self.s.k);
        let start = self.s.lags.max(BURN_IN);
        trajs
            .iter()
            .enumerate()
            .flat_map(|(i, tr)| (start..(tr.len(d_o) + 1).saturating_sub(k)).map(move |t| (i, t)))
            .collect()
    }

    /// The squared error of the window at `t` of `traj` (summed over its steps and
    /// coordinates), with `θ`; with `grad`, `grad += ∂/∂θ` of it.
    fn window(
        &self,
        theta: &[f64],
        traj: &Trajectory,
        t: usize,
        tape: &mut Tape,
        grad: Option<&mut [f64]>,
    ) -> f64 {
        let s = self.s;
        let (d_o, d_a, k, lags) = (s.d_o, s.d_a, s.k, s.lags);
        let (pair, n_hist, n, width) = (d_o + d_a, self.n_hist(), self.n(), self.width());
        let newest = n_hist - pair;
        let (z_obs, z_act) = (s.z.obs, s.z.act);
        let shape = Shape {
            d_o,
            d_a,
            k: 1,
            lags,
        };
        tape.r.resize(shape.dim(), 0.0);
        regressors(shape, s.z, traj, t, &mut tape.r);
        tape.x.resize(n, 0.0);
        tape.feat.resize(k * width, 0.0);
        tape.xs.resize(k * n, 0.0);
        tape.out_adj.resize(k * d_o, 0.0);
        tape.fed_free.resize(k * d_o, false);
        // The history's range: the training range widened to the history's observations.
        let mut lo = self.lo.to_vec();
        let mut hi = self.hi.to_vec();
        for c in 0..d_o {
            for p in 0..lags {
                let o = tape.r[p * pair + c] / z_obs.inv_scale[c] + z_obs.offset[c];
                lo[c] = lo[c].min(o);
                hi[c] = hi[c].max(o);
            }
        }
        let mut loss = 0.0;
        let mut g = vec![0.0; d_o];
        for j in 0..k {
            for i in 0..d_a {
                tape.r[n_hist + i] =
                    (traj.act[(t + j) * d_a + i] - z_act.offset[i]) * z_act.inv_scale[i];
            }
            tape.x.copy_from_slice(&tape.r[..n]);
            self.f.form.rewrite(d_o, d_a, lags, &mut tape.x);
            let feat = &mut tape.feat[j * width..(j + 1) * width];
            features(&self.f.map, self.layout(), &tape.x, feat);
            tape.xs[j * n..(j + 1) * n].copy_from_slice(&tape.x);
            for (c, g) in g.iter_mut().enumerate() {
                // Δz_c = Σ_i f_i θ_{i,c}
                let dz: f64 = (0..width).map(|i| feat[i] * theta[i * d_o + c]).sum();
                let (inv, off) = (z_obs.inv_scale[c], z_obs.offset[c]);
                let level = (tape.r[newest + c] + dz) / inv + off;
                let o = clamp(level, self.lo[c], self.hi[c]);
                let e = o - traj.obs[(t + j) * d_o + c];
                loss += e * e;
                tape.out_adj[j * d_o + c] = if o == level { 2.0 * e } else { 0.0 };
                let fed = clamp(level, lo[c], hi[c]);
                tape.fed_free[j * d_o + c] = fed == level;
                *g = (fed - off) * inv;
            }
            tape.r.copy_within(pair..n_hist, 0);
            tape.r.copy_within(n_hist..n, newest + d_o);
            tape.r[newest..newest + d_o].copy_from_slice(&g);
        }
        if let Some(grad) = grad {
            self.backward(theta, tape, grad);
        }
        loss
    }

    /// The reverse sweep of [`Rollout::window`]'s forward pass: `grad += ∂L_window/∂θ`.
    fn backward(&self, theta: &[f64], tape: &mut Tape, grad: &mut [f64]) {
        let s = self.s;
        let (d_o, d_a, lags) = (s.d_o, s.d_a, s.lags);
        let (pair, n_hist, n, width) = (d_o + d_a, self.n_hist(), self.n(), self.width());
        let newest = n_hist - pair;
        let nf = self.f.map.num_freqs;
        let (freqs, inv_r) = (&self.f.map.freqs, &self.f.map.inv_scale);
        let layout = self.layout();
        let per = 1 + layout.terms();
        let (lin, unread) = (2 * nf * per, layout.unread());
        let inputs: Vec<usize> = pscm_core::linear::affine_inputs(s.d_o, s.d_a, s.lags).collect();
        let mut phi_adj = vec![0.0; 2 * nf];
        tape.ar.clear();
        tape.ar.resize(n_hist, 0.0);
        tape.arj.resize(n_hist, 0.0);
        tape.dfeat.resize(width, 0.0);
        tape.dx.resize(n, 0.0);
        let mut ddz = vec![0.0; d_o];
        for j in (0..s.k).rev() {
            // r_{j+1} = r_j shifted by one pair, its newest observation g_j.
            tape.arj.iter_mut().for_each(|v| *v = 0.0);
            tape.arj[pair..n_hist].copy_from_slice(&tape.ar[..n_hist - pair]);
            for (c, dz) in ddz.iter_mut().enumerate() {
                let inv = s.z.obs.inv_scale[c];
                let fed = if tape.fed_free[j * d_o + c] {
                    tape.ar[newest + c] * inv
                } else {
                    0.0
                };
                let level = tape.out_adj[j * d_o + c] + fed;
                // level = (r_newest + Δz)/inv + off
                *dz = level / inv;
                tape.arj[newest + c] += *dz;
            }
            let feat = &tape.feat[j * width..(j + 1) * width];
            for (i, (&f, df)) in feat.iter().zip(tape.dfeat.iter_mut()).enumerate() {
                let row = &theta[i * d_o..(i + 1) * d_o];
                let g = &mut grad[i * d_o..(i + 1) * d_o];
                let mut acc = 0.0;
                for c in 0..d_o {
                    g[c] += f * ddz[c];
                    acc += row[c] * ddz[c];
                }
                *df = acc;
            }
            // φ̄_i: f̄_i, or for a control-affine step Σ_l w_l·f̄_{i(1+m)+l} (w_0 = 1); φ_i
            // itself is f_{i(1+m)}.
            let x = &tape.xs[j * n..(j + 1) * n];
            for (i, a) in phi_adj.iter_mut().enumerate() {
                let d = &tape.dfeat[i * per..(i + 1) * per];
                *a = if per == 1 {
                    d[0]
                } else {
                    d[0] + inputs
                        .iter()
                        .zip(&d[1..])
                        .map(|(&c, &v)| x[c] * v)
                        .sum::<f64>()
                };
            }
            let phi = |i: usize| feat[i * per];
            // x̄ = f̄_lin (where W_1 reads the column) + diag(inv_r)·Ωᵀū; a control-affine
            // step's multipliers are actions, which θ does not move: their adjoint is not needed.
            tape.dx.iter_mut().for_each(|v| *v = 0.0);
            for i in 0..nf {
                let du = -phi(nf + i) * phi_adj[i] + phi(i) * phi_adj[nf + i];
                if du != 0.0 {
                    let row = &freqs[i * n..(i + 1) * n];
                    for (dx, &w) in tape.dx.iter_mut().zip(row) {
                        *dx += w * du;
                    }
                }
            }
            for (c, (dx, &inv)) in tape.dx.iter_mut().zip(inv_r).enumerate() {
                let direct = if unread.contains(&c) {
                    0.0
                } else {
                    tape.dfeat[lin + c]
                };
                *dx = direct + inv * *dx;
            }
            // Through the form's rewrite x[p] = r[p+1] − r[p] (older observations).
            for i in 0..n_hist {
                tape.arj[i] += tape.dx[i];
            }
            if self.f.form == pscm_core::linear::StepForm::Differences {
                for p in 0..lags.saturating_sub(1) {
                    for c in 0..d_o {
                        let at = p * pair + c;
                        // arj[at] took +dx[at] above; the rewrite's is −dx[at].
                        tape.arj[at] -= 2.0 * tape.dx[at];
                        tape.arj[at + pair] += tape.dx[at];
                    }
                }
            }
            std::mem::swap(&mut tape.ar, &mut tape.arj);
        }
    }

    /// Mean window error of `theta` over `windows` of `trajs`, and with `grad` the sum of the
    /// windows' gradients into it (divided by the windows), pieces of [`PIECE`] windows on
    /// the threads, summed in order.
    fn loss(
        &self,
        theta: &[f64],
        trajs: &[&Trajectory],
        windows: &[(usize, usize)],
        grad: Option<&mut [f64]>,
    ) -> f64 {
        if windows.is_empty() {
            return f64::INFINITY;
        }
        let want_grad = grad.is_some();
        let pieces: Vec<&[(usize, usize)]> = windows.chunks(PIECE).collect();
        let results = crate::parallel::map(crate::parallel::jobs(), &pieces, |_, piece| {
            let mut tape = Tape::default();
            let mut g = if want_grad {
                vec![0.0; theta.len()]
            } else {
                Vec::new()
            };
            let mut loss = 0.0;
            for &(i, t) in piece.iter() {
                let gr = want_grad.then_some(g.as_mut_slice());
                loss += self.window(theta, trajs[i], t, &mut tape, gr);
            }
            (loss, g)
        });
        let scale = 1.0 / windows.len() as f64;
        let mut total = 0.0;
        let mut grad = grad;
        if let Some(grad) = grad.as_deref_mut() {
            grad.iter_mut().for_each(|v| *v = 0.0);
        }
        for (loss, g) in results {
            total += loss;
            if let Some(grad) = grad.as_deref_mut() {
                grad.iter_mut().zip(&g).for_each(|(a, b)| *a += b * scale);
            }
        }
        let mean = total * scale;
        if mean.is_finite() {
            mean
        } else {
            f64::INFINITY
        }
    }
}

/// Refines `f`'s `θ = [U_r ; W_1]` through its rollout for at most `epochs` epochs over the
/// windows of `train`, keeping the θ of lowest error on the windows of `stop` (the ridge's
/// when none is lower). `lo`, `hi`: the observation clamp the model will have (the range of
/// the trajectories it was fitted on).
pub fn refine(
    s: &Setup<'_>,
    f: &mut Fitted,
    train: &[&Trajectory],
    stop: &[&Trajectory],
    lo: &[f64],
    hi: &[f64],
    epochs: usize,
) -> Refined {
    let fixed = f.clone();
    let ro = Rollout {
        s,
        f: &fixed,
        lo,
        hi,
    };
    let (train_w, stop_w) = (ro.windows(train), ro.windows(stop));
    let mut theta = ro.theta();
    let train_before = ro.loss(&theta, train, &train_w, None);
    let stop_before = ro.loss(&theta, stop, &stop_w, None);
    let mut report = Refined {
        epochs: 0,
        best_epoch: 0,
        train_before,
        train_after: train_before,
        stop_before,
        stop_after: stop_before,
    };
    if epochs == 0 || train_w.is_empty() || stop_w.is_empty() || !stop_before.is_finite() {
        return report;
    }
    // W_1's rows of the oldest action stay 0 (the map does not read it): their gradient is 0.
    let mut best = (stop_before, theta.clone());
    let mut stepper = Stepper::new(Optimizer::Adam, theta.len());
    let mut schedule = Schedule::new(LEARNING_RATE, PATIENCE, MAX_HALVINGS);
    let mut rng = ChaCha8Rng::seed_from_u64(s.seed ^ ORDER_STREAM);
    let mut order: Vec<usize> = (0..train_w.len()).collect();
    let mut grad = vec![0.0; theta.len()];
    // θ̄ ← β θ̄ + (1 − β) θ after every step: the stopping error is of θ̄.
    let mut avg = theta.clone();
    for epoch in 1..=epochs {
        order.shuffle(&mut rng);
        for batch in order.chunks(BATCH) {
            let windows: Vec<(usize, usize)> = batch.iter().map(|&i| train_w[i]).collect();
            ro.loss(&theta, train, &windows, Some(&mut grad));
            stepper.step(
                &mut [&mut theta[..]],
                &[&grad[..]],
                schedule.lr,
                1.0,
                &[0.0],
            );
            avg.iter_mut()
                .zip(&theta)
                .for_each(|(a, t)| *a = AVERAGE * *a + (1.0 - AVERAGE) * t);
        }
        report.epochs = epoch;
        let err = ro.loss(&avg, stop, &stop_w, None);
        if err < best.0 {
            best = (err, avg.clone());
            report.best_epoch = epoch;
            schedule.improved();
            continue;
        }
        match schedule.stale(!err.is_finite()) {
            Verdict::Continue => {}
            Verdict::Halve => {
                theta.clone_from(&best.1);
                avg.clone_from(&best.1);
                stepper.reset();
            }
            Verdict::Stop => break,
        }
    }
    let (stop_after, theta) = best;
    report.stop_after = stop_after;
    report.train_after = ro.loss(&theta, train, &train_w, None);
    let split = f.map.proj.len();
    f.map.proj = theta[..split].to_vec();
    f.w = theta[split..].to_vec();
    report
}

/// `x` clamped to `[lo, hi]` as the core clamps (NaN stays NaN; never a panic).
fn clamp(x: f64, lo: f64, hi: f64) -> f64 {
    if x < lo {
        lo
    } else if x > hi {
        hi
    } else {
        x
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::observation_range;
    use crate::data::synth::{SynthConfig, generate};
    use crate::fit::features::FeatureMap;
    use crate::fit::linear::Standardise;
    use crate::fit::recursive::tests::z_map;
    use pscm_core::linear::StepForm;

    /// The standardisations of the tests' two observations and one action.
    struct Units {
        obs: FeatureMap,
        act: FeatureMap,
        mean: [f64; 2],
        scale: [f64; 2],
    }

    fn units() -> Units {
        Units {
            obs: z_map(vec![0.1, 0.0], vec![1.7, 1.2]),
            act: z_map(vec![0.0], vec![3.0]),
            mean: [0.05, 0.0],
            scale: [0.6, 0.7],
        }
    }

    /// The recursive path's setup over `u`: horizon `k`, `lags`, `features`, λ, the form and
    /// step, no history noise.
    fn setup(
        u: &Units,
        k: usize,
        lags: usize,
        features: usize,
        lambda: f64,
        (form, affine): (StepForm, bool),
    ) -> Setup<'_> {
        Setup {
            d_o: 2,
            d_a: 1,
            k,
            lags,
            features,
            block: features.max(1),
            lambda: Some(lambda),
            noise: Some(0.0),
            bandwidth_scale: None,
            form: Some(form),
            affine: Some(affine),
            seed: 3,
            bandwidth_percentile: 50.0,
            bandwidth_rows: 200,
            refine: 0,
            z: Standardise {
                obs: &u.obs,
                act: &u.act,
            },
            obs_mean: &u.mean,
            obs_scale: &u.scale,
        }
    }

    /// Two-dimensional observations (the synth position and a nonlinear function of it), so
    /// the coordinates mix in the step.
    fn data() -> Vec<Trajectory> {
        let ds = generate(&SynthConfig {
            trajectories: 4,
            steps: 40,
            ..SynthConfig::default()
        });
        ds.trajectories
            .into_iter()
            .map(|t| Trajectory {
                obs: t.obs.iter().flat_map(|&o| [o, (2.0 * o).sin()]).collect(),
                ..t
            })
            .collect()
    }

    /// The forward pass is the core's rollout (clamps and form included), and the gradient
    /// of the window loss is the central finite difference of it, entry by entry, in both
    /// forms, plain and control-affine, with a clamp that binds.
    #[test]
    fn the_rollouts_gradient_is_its_finite_difference_and_its_forecast_the_cores() {
        let trajs = data();
        let refs: Vec<&Trajectory> = trajs.iter().collect();
        let u = units();
        let (mean, scale) = (u.mean, u.scale);
        let kinds = [StepForm::Levels, StepForm::Differences]
            .into_iter()
            .flat_map(|f| [(f, false), (f, true)]);
        for (form, affine) in kinds {
            let s = setup(&u, 4, 3, 6, 1e-3, (form, affine));
            let f = super::super::fit(&s, &refs[..3], &[]).unwrap();
            assert_eq!(f.affine, affine);
            // L = 3, d_a = 1: three multipliers, U_r 2D × 4·d_o.
            let per = if affine { 4 } else { 1 };
            assert_eq!(f.map.proj.len(), 2 * 6 * per * 2);
            let (lo, mut hi) = observation_range(&refs[..3], 2);
            // A clamp inside the data's range, so that some steps are clamped.
            hi[0] -= 0.5 * (hi[0] - lo[0]);
            let ro = Rollout {
                s: &s,
                f: &f,
                lo: &lo,
                hi: &hi,
            };
            let theta = ro.theta();
            // The forecast is the core's: the loss of a window from the core's forecast.
            let units = super::super::units(&s, &lo, &hi);
            let core = super::super::linear_ref(&f, s.lags);
            let mut out = vec![0.0; s.k * 2];
            let mut tape = Tape::default();
            let mut clamped = 0;
            for t in 10..30 {
                super::super::window_forecast(&s, &core, &units, refs[3], t, &mut out);
                let expected: f64 = (0..s.k * 2)
                    .map(|i| {
                        let c = i % 2;
                        let pred = out[i] * scale[c] + mean[c];
                        clamped += usize::from(pred >= hi[c] - 1e-9);
                        (pred - refs[3].obs[t * 2 + i]).powi(2)
                    })
                    .sum();
                let got = ro.window(&theta, refs[3], t, &mut tape, None);
                assert!(
                    (got - expected).abs() < 1e-9 * (1.0 + expected),
                    "{form:?} affine {affine} t {t}: {got} against the core's {expected}"
                );
            }
            assert!(clamped > 0, "the clamp binds somewhere");
            // The gradient against central differences.
            let windows: Vec<(usize, usize)> = (10..30).map(|t| (3, t)).collect();
            let mut grad = vec![0.0; theta.len()];
            ro.loss(&theta, &refs, &windows, Some(&mut grad));
            let mut worst = 0.0f64;
            for i in 0..theta.len() {
                let h = 1e-6 * (1.0 + theta[i].abs());
                let mut tp = theta.clone();
                tp[i] += h;
                let up = ro.loss(&tp, &refs, &windows, None);
                tp[i] -= 2.0 * h;
                let down = ro.loss(&tp, &refs, &windows, None);
                let fd = (up - down) / (2.0 * h);
                let err = (fd - grad[i]).abs() / (1e-6 + fd.abs().max(grad[i].abs()));
                worst = worst.max(err);
                assert!(
                    err < 1e-4,
                    "{form:?} affine {affine} θ[{i}]: analytic {} finite difference {fd}",
                    grad[i]
                );
            }
            assert!(
                grad.iter().any(|g| g.abs() > 1e-6),
                "{form:?} affine {affine}: a gradient"
            );
            eprintln!("{form:?} affine {affine}: worst relative gradient error {worst:.2e}");
        }
    }

    /// The refinement lowers the rollout's error on the training windows and never returns a
    /// θ worse than the ridge's on the stopping ones; same seed, same bits, on one thread or
    /// two.
    #[test]
    fn refining_the_rollout_keeps_the_best_stopping_error_with_the_same_bits_on_any_thread_count() {
        let trajs = data();
        let refs: Vec<&Trajectory> = trajs.iter().collect();
        let u = units();
        let s = setup(&u, 5, 2, 20, 1e-2, (StepForm::Differences, true));
        let (lo, hi) = observation_range(&refs[..3], 2);
        let run = |jobs: usize, stop: &[&Trajectory]| {
            crate::parallel::with_jobs(jobs, || {
                let mut f = super::super::fit(&s, &refs[..3], &[]).unwrap();
                let report = refine(&s, &mut f, &refs[..3], stop, &lo, &hi, 8);
                (f, report)
            })
        };
        let (f1, r1) = run(1, &refs[3..]);
        let (f2, r2) = run(2, &refs[3..]);
        assert_eq!((&f1.w, &f1.map.proj), (&f2.w, &f2.map.proj));
        assert_eq!(r1, r2);
        assert!(r1.epochs >= 1, "{r1:?}");
        assert!(r1.stop_after <= r1.stop_before, "{r1:?}");
        if r1.best_epoch > 0 {
            assert!(r1.stop_after < r1.stop_before, "{r1:?}");
        }
        // Stopped on the training windows themselves, their error falls.
        let (_, own) = run(2, &refs[..3]);
        assert!(own.best_epoch > 0, "{own:?}");
        assert!(own.train_after < own.train_before, "{own:?}");
        assert_eq!(own.train_after, own.stop_after);
    }
}
