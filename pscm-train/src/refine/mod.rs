//! Local refinement by back-propagation through time (docs/algorithm.md §7).
//!
//! Two-stage regression is consistent but statistically inefficient; it initialises a local
//! optimisation of the k-step forecast loss over the training trajectories,
//!
//! `L = (1/N) Σ_t Σ_{h,c} w_h·s_c²·(W_hᵀ(q_t⊗ψa_t) − ō_t)_{h,c}²`, s_c = obs_scale_c (raw
//! units), w_h = h^α / mean_h(h^α) (α = `horizon_weight_power`, 0: every horizon alike),
//!
//! where q_t runs the filter of §5 from q_0 (and ŷ adds the linear path's W_linᵀx_t, if the
//! model has one), with respect to W_ex, W_oo, W_h, q_0 and W_lin. The
//! gradient is exact reverse mode through every step, the regularised solve included
//! (`d(G⁻¹) = −G⁻¹·dG·G⁻¹`). The forward pass here keeps every intermediate of the core's step
//! on a tape; a test holds it equal to `pscm_core::step`.
//!
//! - [`tape`]: the parameters, the sequences and the forward step with its tape;
//! - [`adjoint`]: the loss and its gradient, the reverse sweep;
//! - [`run`]: the epochs, early stopping and the learning curve.

pub mod adjoint;
pub mod run;
pub mod tape;

pub use adjoint::{loss_and_grad, loss_and_grad_with_state_adjoint};
pub use run::{CurvePoint, RefineReport, RefineRun, refine};
pub use tape::{BLOCK_NAMES, Params, Sequence, horizon_weights};

/// The small perturbed model every test of the refinement starts from.
#[cfg(test)]
mod fixture {
    use crate::data::Trajectory;
    use crate::data::synth::{SynthConfig, generate};
    use crate::fit::config::Config;
    use crate::fit::model::Model;
    use rand::Rng;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// A small trained model with its weights perturbed at random (so nothing is at an
    /// optimum or symmetric), and its featurised training sequences.
    pub fn small(seed: u64) -> (Model, Vec<Trajectory>) {
        let ds = generate(&SynthConfig {
            trajectories: 3,
            steps: 40,
            seed,
            ..Default::default()
        });
        let cfg = Config {
            num_freqs: 16,
            p: 3,
            past: 4,
            horizon: 3,
            seed,
            // Seed 6 models increments (the loss on their running sums), seed 8 has a
            // linear path, seed 9 a recursive one (its rollout a fixed part of the targets),
            // seed 10 the bilinear filter.
            increments: seed == 6,
            linear: (seed == 8 || seed == 9).then_some(crate::fit::config::LinearConfig {
                lags: 2,
                lambda: 1e-3,
                recursive: (seed == 9).then_some(crate::fit::config::RecursiveConfig::new(6)),
            }),
            bilinear: (seed == 10).then_some(crate::fit::config::BilinearConfig { rank: 5 }),
            ..Config::default()
        };
        let refs: Vec<&Trajectory> = ds.trajectories.iter().collect();
        let mut m = crate::fit::two_stage::fit(&refs, 1, 1, &cfg, &|_| {}).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(seed + 100);
        let lin = m.linear.as_mut().map(|l| &mut l.w);
        let bl = m
            .bilinear
            .as_mut()
            .map(|b| [&mut b.u_q, &mut b.u_o, &mut b.u_a, &mut b.u_out]);
        let blocks = [&mut m.w_ex, &mut m.w_oo, &mut m.w_h, &mut m.q0];
        for block in blocks
            .into_iter()
            .chain(lin)
            .chain(bl.into_iter().flatten())
        {
            for w in block.iter_mut() {
                *w *= 1.0 + 0.1 * rng.random_range(-1.0..1.0);
            }
        }
        (m, ds.trajectories)
    }
}
