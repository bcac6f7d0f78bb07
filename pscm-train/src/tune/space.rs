//! The search space of `tune`: a list of values per setting, and a trial's settings as one
//! index into each list (so that trials can be drawn, mutated and told apart exactly).

use crate::fit::config::{
    BilinearConfig, Config, LinearConfig, RecursiveConfig, RefineConfig, RefineScope, Stage1Method,
};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// The structural settings: everything the two-stage fit depends on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Structure(pub [usize; STRUCTURE_AXES]);

/// The refinement's settings: step, weight decay, batch, scope.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Refinement(pub [usize; REFINEMENT_AXES]);

/// Number of structural settings searched.
pub const STRUCTURE_AXES: usize = 14;
/// Number of refinement settings searched.
pub const REFINEMENT_AXES: usize = 4;

/// The values each setting may take. The defaults bracket the paper's settings and the
/// README's hand-found ones by a factor of a few on each side; p stops at 50 because a
/// refinement epoch costs ∝ p³ (p = 60: ≈ 3.7× the time of p = 40 on synth).
#[derive(Clone, Debug, PartialEq)]
pub struct Space {
    /// State dimension p.
    pub p: Vec<usize>,
    /// Ridge regulariser λ.
    pub lambda: Vec<f64>,
    /// Filter regulariser λ_filter.
    pub lambda_filter: Vec<f64>,
    /// Random Fourier frequencies D.
    pub num_freqs: Vec<usize>,
    /// Past window L.
    pub past: Vec<usize>,
    /// Bandwidth percentile.
    pub bandwidth_percentile: Vec<f64>,
    /// Stage-1 method.
    pub method: Vec<Stage1Method>,
    /// Model increments.
    pub increments: Vec<bool>,
    /// Linear history kernel.
    pub history_linear: Vec<bool>,
    /// Lags of the linear path beside the state (0 = none).
    pub linear: Vec<usize>,
    /// Orthogonal random features.
    pub orthogonal: Vec<bool>,
    /// Random features of the linear path's recursive form (0 = the direct form; ignored
    /// without a linear path or with increments).
    pub recursive: Vec<usize>,
    /// Epochs of the recursive form's refinement through its rollout (0 = none; ignored
    /// without the recursive form).
    pub recursive_refine: Vec<usize>,
    /// The bilinear filter (at its default rank, 2p) in place of kernel Bayes rule.
    pub bilinear: Vec<bool>,
    /// Refinement step size.
    pub learning_rate: Vec<f64>,
    /// Refinement weight decay.
    pub weight_decay: Vec<f64>,
    /// Refinement batch (trajectories; 0 = all).
    pub batch: Vec<usize>,
    /// What the refinement moves.
    pub scope: Vec<RefineScope>,
}

impl Space {
    /// The default space for trajectories of at least `min_len` steps and horizon `k`: past
    /// windows that leave a training window in the shortest trajectory (L + k + 1 ≤ min_len).
    /// `None` when not even the shortest window (L = 5) fits.
    pub fn for_data(min_len: usize, k: usize) -> Option<Space> {
        let past: Vec<usize> = [5, 10, 20, 30]
            .into_iter()
            .filter(|l| l + k < min_len)
            .collect();
        if past.is_empty() {
            return None;
        }
        Some(Space {
            p: vec![10, 20, 30, 40, 50],
            lambda: vec![1e-3, 1e-2, 3e-2, 0.1, 0.3, 1.0],
            lambda_filter: vec![1e-4, 1e-3, 1e-2],
            num_freqs: vec![50, 100, 250, 500, 1000, 2000],
            past,
            bandwidth_percentile: vec![25.0, 50.0, 75.0, 90.0],
            method: vec![Stage1Method::Joint, Stage1Method::Conditional],
            increments: vec![false, true],
            history_linear: vec![false, true],
            linear: vec![0, 2, 5, 10, 20],
            orthogonal: vec![false, true],
            recursive: vec![0, 500, 1000, 2000],
            recursive_refine: vec![0, 60],
            bilinear: vec![false, true],
            learning_rate: vec![3e-4, 1e-3, 3e-3],
            weight_decay: vec![0.0, 0.1, 1.0],
            batch: vec![1, 2, 0],
            // `all` is left out: it gives up regenerated frequencies, for no gain on
            // validation over `filter` on average (docs/ACCURACY.md).
            scope: vec![RefineScope::Weights, RefineScope::Filter],
        })
    }

    fn structure_sizes(&self) -> [usize; STRUCTURE_AXES] {
        [
            self.p.len(),
            self.lambda.len(),
            self.lambda_filter.len(),
            self.num_freqs.len(),
            self.past.len(),
            self.bandwidth_percentile.len(),
            self.method.len(),
            self.increments.len(),
            self.history_linear.len(),
            self.linear.len(),
            self.orthogonal.len(),
            self.recursive.len(),
            self.recursive_refine.len(),
            self.bilinear.len(),
        ]
    }

    fn refinement_sizes(&self) -> [usize; REFINEMENT_AXES] {
        [
            self.learning_rate.len(),
            self.weight_decay.len(),
            self.batch.len(),
            self.scope.len(),
        ]
    }

    /// How many refinement settings there are (every combination).
    pub fn refinements(&self) -> usize {
        self.refinement_sizes().iter().product()
    }

    /// The structure nearest to `cfg`'s settings (each setting its closest value): where the
    /// search starts, so that its result is never worse on validation than the defaults.
    pub fn nearest(&self, cfg: &Config) -> Structure {
        fn near<T: Copy>(xs: &[T], d: impl Fn(T) -> f64) -> usize {
            (0..xs.len())
                .min_by(|&a, &b| d(xs[a]).total_cmp(&d(xs[b])))
                .unwrap_or(0)
        }
        let log = |a: f64, b: f64| (a.ln() - b.ln()).abs();
        let recursive = cfg.linear.as_ref().and_then(|l| l.recursive.as_ref());
        Structure([
            near(&self.p, |v| log(v as f64, cfg.p as f64)),
            near(&self.lambda, |v| log(v, cfg.lambda)),
            near(&self.lambda_filter, |v| log(v, cfg.lambda_filter)),
            near(&self.num_freqs, |v| log(v as f64, cfg.num_freqs as f64)),
            near(&self.past, |v| (v as f64 - cfg.past as f64).abs()),
            near(&self.bandwidth_percentile, |v| {
                (v - cfg.bandwidth_percentile).abs()
            }),
            near(&self.method, |v| f64::from(u8::from(v != cfg.method))),
            near(&self.increments, |v| {
                f64::from(u8::from(v != cfg.increments))
            }),
            near(&self.history_linear, |v| {
                f64::from(u8::from(v != cfg.history_linear))
            }),
            near(&self.linear, |v| {
                (v as f64 - cfg.linear.as_ref().map_or(0, |l| l.lags) as f64).abs()
            }),
            near(&self.orthogonal, |v| {
                f64::from(u8::from(v != cfg.orthogonal_features))
            }),
            near(&self.recursive, |v| {
                log(
                    v as f64 + 1.0,
                    recursive.map_or(0, |r| r.features) as f64 + 1.0,
                )
            }),
            near(&self.recursive_refine, |v| {
                log(
                    v as f64 + 1.0,
                    recursive.map_or(0, |r| r.refine) as f64 + 1.0,
                )
            }),
            near(&self.bilinear, |v| {
                f64::from(u8::from(v != cfg.bilinear.is_some()))
            }),
        ])
    }

    /// A structure drawn uniformly.
    pub fn random_structure(&self, rng: &mut ChaCha8Rng) -> Structure {
        Structure(self.structure_sizes().map(|n| rng.random_range(0..n)))
    }

    /// A refinement drawn uniformly.
    pub fn random_refinement(&self, rng: &mut ChaCha8Rng) -> Refinement {
        Refinement(self.refinement_sizes().map(|n| rng.random_range(0..n)))
    }

    /// `parent` with one or two settings moved to another of their values (settings with a
    /// single value never move).
    pub fn mutate(&self, parent: Structure, rng: &mut ChaCha8Rng) -> Structure {
        let sizes = self.structure_sizes();
        let movable: Vec<usize> = (0..STRUCTURE_AXES).filter(|&a| sizes[a] > 1).collect();
        let mut child = parent;
        if movable.is_empty() {
            return child;
        }
        // One or two distinct settings, each to another of its values, uniformly.
        let first = rng.random_range(0..movable.len());
        let mut axes = vec![movable[first]];
        if movable.len() > 1 && rng.random_bool(0.5) {
            let second = rng.random_range(0..movable.len() - 1);
            axes.push(movable[if second >= first { second + 1 } else { second }]);
        }
        for axis in axes {
            let other = rng.random_range(0..sizes[axis] - 1);
            child.0[axis] = if other >= child.0[axis] {
                other + 1
            } else {
                other
            };
        }
        child
    }

    /// `base` with the structure's settings (refinement off; a linear path's λ is `base`'s,
    /// or 1e-3).
    pub fn config(&self, base: &Config, s: Structure) -> Config {
        let [
            p,
            lambda,
            lambda_filter,
            d,
            past,
            bw,
            method,
            inc,
            hist,
            lin,
            orth,
            rec,
            rec_refine,
            bilinear,
        ] = s.0;
        let linear_lambda = base.linear.as_ref().map_or(1e-3, |l| l.lambda);
        Config {
            p: self.p[p],
            lambda: self.lambda[lambda],
            lambda_filter: self.lambda_filter[lambda_filter],
            num_freqs: self.num_freqs[d],
            past: self.past[past],
            bandwidth_percentile: self.bandwidth_percentile[bw],
            method: self.method[method],
            increments: self.increments[inc],
            history_linear: self.history_linear[hist],
            orthogonal_features: self.orthogonal[orth],
            linear: (self.linear[lin] > 0).then(|| LinearConfig {
                lags: self.linear[lin],
                lambda: linear_lambda,
                recursive: (self.recursive[rec] > 0 && !self.increments[inc]).then(|| {
                    RecursiveConfig {
                        features: self.recursive[rec],
                        block: None,
                        lambda: None,
                        noise: None,
                        bandwidth: None,
                        form: None,
                        affine: None,
                        refine: self.recursive_refine[rec_refine],
                    }
                }),
            }),
            refine: None,
            bilinear: self.bilinear[bilinear].then(|| BilinearConfig {
                rank: crate::fit::bilinear::default_rank(self.p[p]),
            }),
            ..base.clone()
        }
    }

    /// The refinement settings of `r` for `epochs` epochs (patience 10, 10 halvings: the
    /// README's hand-found schedule; the batch order seeded by `seed`).
    pub fn refine_config(&self, r: Refinement, epochs: usize, seed: u64) -> RefineConfig {
        let [lr, wd, batch, scope] = r.0;
        RefineConfig {
            iterations: epochs,
            learning_rate: self.learning_rate[lr],
            weight_decay: self.weight_decay[wd],
            batch: self.batch[batch],
            scope: self.scope[scope],
            patience: 10,
            max_halvings: 10,
            seed,
            ..RefineConfig::default()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn the_paper_defaults_are_a_point_of_the_space_and_mutations_stay_inside() {
        let space = Space::for_data(250, 10).unwrap();
        let base = Config::default();
        let s = space.nearest(&base);
        let cfg = space.config(&base, s);
        assert_eq!(cfg, Config { ..base.clone() });
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let sizes = space.structure_sizes();
        for _ in 0..200 {
            let child = space.mutate(s, &mut rng);
            assert_ne!(child, s, "a mutation moves at least one setting");
            let moved = (0..STRUCTURE_AXES)
                .filter(|&a| child.0[a] != s.0[a])
                .count();
            assert!((1..=2).contains(&moved));
            assert!((0..STRUCTURE_AXES).all(|a| child.0[a] < sizes[a]));
            space.config(&base, child).check().unwrap();
        }
        let r = space.refine_config(space.random_refinement(&mut rng), 7, 3);
        assert_eq!((r.iterations, r.patience, r.seed), (7, 10, 3));
    }

    #[test]
    fn short_trajectories_narrow_the_past_window() {
        assert_eq!(Space::for_data(30, 10).unwrap().past, vec![5, 10]);
        assert!(Space::for_data(15, 10).is_none());
    }
}
