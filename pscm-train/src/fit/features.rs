//! Random Fourier feature maps, fitted on training rows (docs/algorithm.md §2):
//! bandwidth by the median trick, frequencies from the core's portable generator, projection
//! by randomised SVD. Applying a fitted map in batch is the same formula as
//! [`pscm_core::FeatureMapRef::apply`], computed with faer's matrix product.

use crate::fit::trig;
use crate::linalg::rows::{CACHE_BYTES, Rows};
use crate::linalg::{LinalgError, RsvdConfig, project_on_left_singular_vectors};
use faer::{Mat, MatRef};
use pscm_core::rng::standard_normal;
use rand::SeedableRng;
use rand::seq::index::sample;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Settings shared by every feature map of a model.
#[derive(Clone, Copy, Debug)]
pub struct FeatureConfig {
    /// Number of random frequencies D.
    pub num_freqs: usize,
    /// Projection dimension p (capped at 2D).
    pub out_dim: usize,
    /// Percentile of pairwise squared distances that sets σ² (50 = median trick).
    pub bandwidth_percentile: f64,
    /// Rows subsampled for the bandwidth.
    pub bandwidth_rows: usize,
    /// Randomised SVD settings.
    pub rsvd: RsvdConfig,
    /// Model seed.
    pub seed: u64,
    /// Orthogonal random features ([`orthogonal_frequencies`]) instead of i.i.d. Gaussian
    /// frequencies.
    pub orthogonal: bool,
}

/// A fitted map `x ↦ φ(x) = Uᵀz((x − offset)·inv_scale)`.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct FeatureMap {
    /// Seed of the frequencies (the model seed).
    pub seed: u64,
    /// Stream of the frequencies (one per input kind).
    pub stream: u64,
    /// Kernel bandwidth σ.
    pub sigma: f64,
    /// Number of frequencies D.
    pub num_freqs: usize,
    /// Standardisation offset per input coordinate.
    pub offset: Vec<f64>,
    /// Standardisation inverse scale per input coordinate.
    pub inv_scale: Vec<f64>,
    /// Output dimension p.
    pub out_dim: usize,
    /// Projection `U`, `2D×p` row-major.
    pub proj: Vec<f64>,
    /// Frequencies `D×d` row-major (already divided by σ); regenerated from seed, not stored.
    #[serde(skip)]
    pub freqs: Vec<f64>,
    /// Frequencies a refinement moved away from the seed's (`--refine-scope all`): stored in
    /// `model.json`, and what [`FeatureMap::regenerate`] restores. Omitted when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub trained_freqs: Option<Vec<f64>>,
    /// `z` also holds the linear features `s/√d` after the cos and sin blocks (kernel
    /// Gaussian + linear; `proj` is then `(2D+d)×p`). Only the history map, which the core
    /// never runs, is fitted so; omitted from JSON when off.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub linear: bool,
    /// The frequencies are orthogonal random features ([`orthogonal_frequencies`]), which a
    /// device cannot regenerate (it draws i.i.d. Gaussians); omitted from JSON when off.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub orthogonal: bool,
}

/// Frequencies `ω_{j,i} = n_{j·d+i}/σ`, `n` the core's portable standard normals.
pub fn frequencies(seed: u64, stream: u64, d: usize, num_freqs: usize, sigma: f64) -> Vec<f64> {
    (0..num_freqs * d)
        .map(|idx| standard_normal(seed, stream, idx as u64) / sigma)
        .collect()
}

/// Orthogonal random features (Yu et al., NIPS 2016; Choromanski et al., ICLR 2018): the
/// frequencies in blocks of `d`, each block the Gram–Schmidt orthonormalisation of a `d×d`
/// matrix of the core's portable normals (block b: indices `b·d²..(b+1)·d²` of the stream),
/// row r scaled by the norm of an independent normal `d`-vector (the same indices of the
/// stream `stream ^ 0x0C41_0000`), so each row has a Gaussian vector's length, divided by σ.
/// Rows within a block are orthogonal: the kernel estimate's variance falls below i.i.d.
/// frequencies' for the same D. With d = 1 every row is `±|n|/σ`, Gaussian in distribution.
pub fn orthogonal_frequencies(
    seed: u64,
    stream: u64,
    d: usize,
    num_freqs: usize,
    sigma: f64,
) -> Vec<f64> {
    let mut out = Vec::with_capacity(num_freqs * d);
    let blocks = num_freqs.div_ceil(d.max(1));
    for b in 0..blocks {
        let base = (b * d * d) as u64;
        let normal = |i: usize| standard_normal(seed, stream, base + i as u64);
        let mut q: Vec<Vec<f64>> = Vec::with_capacity(d);
        for r in 0..d {
            let raw: Vec<f64> = (0..d).map(|c| normal(r * d + c)).collect();
            // Modified Gram–Schmidt against the rows before: v ← v − (v·q_i)q_i.
            let mut v = raw.clone();
            for prev in &q {
                let dot: f64 = v.iter().zip(prev).map(|(a, b)| a * b).sum();
                v.iter_mut().zip(prev).for_each(|(x, p)| *x -= dot * p);
            }
            let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt();
            // A draw in the span of the rows before has probability 0; keep it Gaussian then.
            let unit: Vec<f64> = if norm > 1e-12 {
                v.iter().map(|x| x / norm).collect()
            } else {
                let n = raw.iter().map(|x| x * x).sum::<f64>().sqrt().max(1e-300);
                raw.iter().map(|x| x / n).collect()
            };
            q.push(unit);
        }
        for (r, row) in q.iter().enumerate() {
            if out.len() == num_freqs * d {
                break;
            }
            let chi = (0..d)
                .map(|c| {
                    standard_normal(seed, stream ^ CHI_STREAM, base + (r * d + c) as u64).powi(2)
                })
                .sum::<f64>()
                .sqrt();
            out.extend(row.iter().map(|x| x * chi / sigma));
        }
    }
    out
}

/// Stream offset of the row lengths of [`orthogonal_frequencies`] (independent of the
/// directions' draws).
const CHI_STREAM: u64 = 0x0C41_0000;

/// σ = sqrt(percentile of pairwise squared distances) over at most `max_rows` random rows.
pub fn bandwidth(x: MatRef<'_, f64>, percentile: f64, max_rows: usize, seed: u64) -> f64 {
    let n = x.nrows();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let idx: Vec<usize> = if n > max_rows {
        sample(&mut rng, n, max_rows).into_vec()
    } else {
        (0..n).collect()
    };
    // The pairs (a, b > a) by blocks of 64 rows a, on the pass's threads, in order.
    const BLOCK: usize = 64;
    let mut d2 = Vec::with_capacity(idx.len() * idx.len().saturating_sub(1) / 2);
    crate::parallel::ordered(
        idx.len().div_ceil(BLOCK),
        |_| (),
        |_: &mut (), block, ()| {
            let mut part = Vec::new();
            for a in block * BLOCK..((block + 1) * BLOCK).min(idx.len()) {
                let i = idx[a];
                for &j in &idx[a + 1..] {
                    let mut s = 0.0;
                    for c in 0..x.ncols() {
                        let diff = x[(i, c)] - x[(j, c)];
                        s += diff * diff;
                    }
                    part.push(s);
                }
            }
            part
        },
        |_, part| d2.extend(part),
    );
    if d2.is_empty() {
        return 1.0;
    }
    let rank = (((percentile / 100.0) * (d2.len() - 1) as f64).round() as usize).min(d2.len() - 1);
    let (_, v, _) = d2.select_nth_unstable_by(rank, f64::total_cmp);
    let sigma = v.sqrt();
    if sigma > 0.0 && sigma.is_finite() {
        sigma
    } else {
        1.0
    }
}

impl FeatureMap {
    /// Input dimension d.
    pub fn input_dim(&self) -> usize {
        self.offset.len()
    }

    /// Fits a map on standardised rows `x` (`N×d`): bandwidth, frequencies, projection.
    /// `offset`/`inv_scale` record the standardisation so raw inputs can be fed later.
    /// Returns the map and `φ` of the training rows (`N×p`).
    pub fn fit(
        x: MatRef<'_, f64>,
        offset: Vec<f64>,
        inv_scale: Vec<f64>,
        stream: u64,
        cfg: &FeatureConfig,
        what: &str,
    ) -> Result<(FeatureMap, Mat<f64>), LinalgError> {
        Self::fit_with(x, offset, inv_scale, stream, cfg, false, what)
    }

    /// [`FeatureMap::fit`], with the linear features appended to `z` when `linear` is set
    /// (kernel `exp(−‖s−s'‖²/2σ²) + sᵀs'/d`).
    pub fn fit_with(
        x: MatRef<'_, f64>,
        offset: Vec<f64>,
        inv_scale: Vec<f64>,
        stream: u64,
        cfg: &FeatureConfig,
        linear: bool,
        what: &str,
    ) -> Result<(FeatureMap, Mat<f64>), LinalgError> {
        let d = x.ncols();
        let sigma = bandwidth(
            x,
            cfg.bandwidth_percentile,
            cfg.bandwidth_rows,
            cfg.seed ^ (stream << 32) ^ 0xB1,
        );
        let draw = if cfg.orthogonal {
            orthogonal_frequencies
        } else {
            frequencies
        };
        let freqs = draw(cfg.seed, stream, d, cfg.num_freqs, sigma);
        let mut map = FeatureMap {
            seed: cfg.seed,
            stream,
            sigma,
            num_freqs: cfg.num_freqs,
            offset,
            inv_scale,
            out_dim: 0,
            proj: Vec::new(),
            freqs,
            trained_freqs: None,
            linear,
            orthogonal: cfg.orthogonal,
        };
        // z(x) is recomputed on every pass of the randomised SVD unless it fits the cache; φ
        // comes from its last pass.
        let (u, phi) = {
            let z = map.rff_rows(x).cached(CACHE_BYTES);
            let seed = cfg.seed ^ (stream << 32) ^ 0x5D;
            project_on_left_singular_vectors(&z, cfg.out_dim, cfg.rsvd, seed, what)?
        };
        map.out_dim = u.ncols();
        map.proj = (0..u.nrows())
            .flat_map(|i| (0..u.ncols()).map(move |j| (i, j)))
            .map(|(i, j)| u[(i, j)])
            .collect();
        Ok((map, phi))
    }

    /// Length of `z`: `2D`, plus `d` with the linear features.
    pub fn z_dim(&self) -> usize {
        2 * self.num_freqs + if self.linear { self.input_dim() } else { 0 }
    }

    /// Regenerates the frequencies after deserialisation (the trained ones, if a refinement
    /// moved them).
    pub fn regenerate(&mut self) {
        let draw = if self.orthogonal {
            orthogonal_frequencies
        } else {
            frequencies
        };
        self.freqs = match &self.trained_freqs {
            Some(f) => f.clone(),
            None => draw(
                self.seed,
                self.stream,
                self.input_dim(),
                self.num_freqs,
                self.sigma,
            ),
        };
    }

    /// Replaces the frequencies by refined ones, which `model.json` then keeps.
    pub fn set_trained_freqs(&mut self, freqs: Vec<f64>) {
        self.freqs.clone_from(&freqs);
        self.trained_freqs = Some(freqs);
    }

    /// The unprojected features `z(s)` (`N×z_dim`) of standardised rows, chunk by chunk:
    /// `z = [D^{−1/2}cos(Ωs) ; D^{−1/2}sin(Ωs) ; s/√d (linear maps only)]`.
    fn rff_rows<'a>(&'a self, x: MatRef<'a, f64>) -> Rows<'a> {
        let (d, nf, width) = (x.ncols(), self.num_freqs, self.z_dim());
        let omega = MatRef::from_row_major_slice(&self.freqs, nf, d);
        let r = 1.0 / (nf as f64).sqrt();
        let r_lin = 1.0 / (d.max(1) as f64).sqrt();
        Rows::from_chunks(width, x.nrows(), move |start, count, out| {
            // u = Ω·Sᵀ (D×count, column i contiguous), then z_i = r·[cos u_i, sin u_i]
            let u = omega * x.subrows(start, count).transpose();
            for i in 0..count {
                let row = &mut out[i * width..(i + 1) * width];
                let (trig, lin) = row.split_at_mut(2 * nf);
                let (cos_part, sin_part) = trig.split_at_mut(nf);
                let args = u
                    .col(i)
                    .try_as_col_major()
                    .expect("a new matrix's columns are contiguous");
                trig::scaled_sin_cos(args.as_slice(), r, sin_part, cos_part);
                for (c, l) in lin.iter_mut().enumerate() {
                    *l = r_lin * x[(start + i, c)];
                }
            }
        })
    }

    /// `φ` of standardised rows `x` (`N×d`), as an `N×p` matrix.
    pub fn apply_std(&self, x: MatRef<'_, f64>) -> Mat<f64> {
        let u = MatRef::from_row_major_slice(&self.proj, self.z_dim(), self.out_dim);
        self.rff_rows(x).times(u)
    }

    /// The core's view of this map. The core has no linear features: a linear map's view
    /// has the wrong projection shape and fails [`pscm_core::ModelRef::new`].
    pub fn as_core(&self) -> pscm_core::FeatureMapRef<'_> {
        use pscm_core::Tensor;
        pscm_core::FeatureMapRef {
            offset: Tensor::vector(&self.offset),
            inv_scale: Tensor::vector(&self.inv_scale),
            freqs: Tensor::f64(&self.freqs, self.num_freqs, self.input_dim()),
            proj: Tensor::f64(&self.proj, self.z_dim(), self.out_dim),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand_distr::{Distribution, StandardNormal};

    fn cfg() -> FeatureConfig {
        FeatureConfig {
            num_freqs: 300,
            out_dim: 8,
            bandwidth_percentile: 50.0,
            bandwidth_rows: 500,
            rsvd: RsvdConfig {
                oversample: 10,
                power_iters: 2,
            },
            seed: 9,
            orthogonal: false,
        }
    }

    #[test]
    fn batch_features_equal_core_features() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let x = Mat::<f64>::from_fn(200, 3, |_, _| StandardNormal.sample(&mut rng));
        let (map, fitted) =
            FeatureMap::fit(x.as_ref(), vec![0.0; 3], vec![1.0; 3], 1, &cfg(), "t").unwrap();
        let batch = map.apply_std(x.as_ref());
        assert!((&fitted - &batch).norm_l2() < 1e-12);
        let core = map.as_core();
        let mut out = vec![0.0; map.out_dim];
        for t in [0, 57, 199] {
            let row: Vec<f64> = (0..3).map(|c| x[(t, c)]).collect();
            core.apply(&row, &mut out);
            for m in 0..map.out_dim {
                assert!(
                    (out[m] - batch[(t, m)]).abs() < 1e-12,
                    "{} vs {}",
                    out[m],
                    batch[(t, m)]
                );
            }
        }
    }

    #[test]
    fn rff_approximates_gaussian_kernel() {
        let sigma = 1.3;
        let d = 2;
        let nf = 20_000;
        let w = frequencies(3, 0, d, nf, sigma);
        let z = |x: [f64; 2]| -> Vec<f64> {
            let mut v = vec![0.0; 2 * nf];
            for j in 0..nf {
                let u = w[j * d] * x[0] + w[j * d + 1] * x[1];
                v[j] = u.cos() / (nf as f64).sqrt();
                v[nf + j] = u.sin() / (nf as f64).sqrt();
            }
            v
        };
        let (a, b) = ([0.2, -0.4], [1.0, 0.5]);
        let approx: f64 = z(a).iter().zip(z(b)).map(|(p, q)| p * q).sum();
        let dist2 = (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2);
        let exact = (-dist2 / (2.0 * sigma * sigma)).exp();
        assert!((approx - exact).abs() < 0.02, "{approx} vs {exact}");
    }

    #[test]
    fn linear_features_add_the_linear_kernel() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let x = Mat::<f64>::from_fn(300, 3, |_, _| StandardNormal.sample(&mut rng));
        let cfg = FeatureConfig {
            num_freqs: 20_000,
            ..cfg()
        };
        let (map, fitted) =
            FeatureMap::fit_with(x.as_ref(), vec![0.0; 3], vec![1.0; 3], 1, &cfg, true, "t")
                .unwrap();
        assert_eq!(map.proj.len(), (2 * 20_000 + 3) * map.out_dim);
        assert!((&fitted - &map.apply_std(x.as_ref())).norm_l2() < 1e-10);
        // z(a)·z(b) ≈ exp(−‖a−b‖²/2σ²) + aᵀb/d
        let pts = Mat::<f64>::from_fn(2, 3, |i, j| [[0.2, -0.4, 0.7], [1.0, 0.5, -0.3]][i][j]);
        let z = map.rff_rows(pts.as_ref()).collect_row_major();
        let w = map.z_dim();
        let approx: f64 = (0..w).map(|c| z[c] * z[w + c]).sum();
        let (a, b) = (pts.row(0), pts.row(1));
        let dist2: f64 = (0..3).map(|c| (a[c] - b[c]).powi(2)).sum();
        let dot: f64 = (0..3).map(|c| a[c] * b[c]).sum();
        let exact = (-dist2 / (2.0 * map.sigma * map.sigma)).exp() + dot / 3.0;
        assert!((approx - exact).abs() < 0.02, "{approx} vs {exact}");
        // Without the flag, z is the Gaussian part alone and the map serialises as before.
        let (plain, _) =
            FeatureMap::fit(x.as_ref(), vec![0.0; 3], vec![1.0; 3], 1, &cfg, "t").unwrap();
        assert_eq!(plain.z_dim(), 2 * 20_000);
        assert!(!serde_json::to_string(&plain).unwrap().contains("linear"));
    }

    #[test]
    fn median_bandwidth_of_known_points() {
        // Points 0, 1, 3 on a line: squared distances 1, 4, 9 → median 4 → σ = 2.
        let x = Mat::<f64>::from_fn(3, 1, |i, _| [0.0, 1.0, 3.0][i]);
        assert_eq!(bandwidth(x.as_ref(), 50.0, 10, 0), 2.0);
    }

    /// Orthogonal features: rows of a block orthogonal, each row's length the norm of its own
    /// normal vector over σ, a last partial block cut at D, the same bits from the same seed;
    /// and the kernel estimate of a pair at d = 10 closer to exp(−‖x−y‖²/2σ²) than i.i.d.
    /// frequencies' over 200 seeds.
    #[test]
    fn orthogonal_frequencies_are_orthogonal_blocks_of_gaussian_lengths() {
        let (d, nf, sigma) = (4, 10, 2.0);
        let w = orthogonal_frequencies(5, 3, d, nf, sigma);
        assert_eq!(w.len(), nf * d);
        assert_eq!(w, orthogonal_frequencies(5, 3, d, nf, sigma));
        let row = |j: usize| &w[j * d..(j + 1) * d];
        let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>();
        for block in 0..2 {
            for r in 0..d {
                for q in 0..r {
                    let (a, b) = (row(block * d + r), row(block * d + q));
                    assert!(
                        dot(a, b).abs() < 1e-12 * (1.0 + dot(a, a)),
                        "{block} {r} {q}"
                    );
                }
                let chi = (0..d)
                    .map(|c| {
                        standard_normal(5, 3 ^ CHI_STREAM, (block * d * d + r * d + c) as u64)
                            .powi(2)
                    })
                    .sum::<f64>()
                    .sqrt();
                let len = dot(row(block * d + r), row(block * d + r)).sqrt();
                assert!((len - chi / sigma).abs() < 1e-12, "{len} {chi}");
            }
        }
        // Rows of different blocks are not orthogonal in general.
        assert!(dot(row(0), row(4)).abs() > 1e-6);
        // The kernel estimate k̂ = (1/D)Σ cos(ω_jᵀ(x − y)) against exp(−‖x−y‖²/2σ²).
        let (d, nf) = (10, 20);
        let delta: Vec<f64> = (0..d).map(|i| 0.3 * ((i as f64) * 0.7).sin()).collect();
        let truth = (-dot(&delta, &delta) / 2.0).exp();
        let mse = |draw: fn(u64, u64, usize, usize, f64) -> Vec<f64>| {
            (0..200u64)
                .map(|seed| {
                    let w = draw(seed, 1, d, nf, 1.0);
                    let k = (0..nf)
                        .map(|j| dot(&w[j * d..(j + 1) * d], &delta).cos())
                        .sum::<f64>()
                        / nf as f64;
                    (k - truth).powi(2)
                })
                .sum::<f64>()
                / 200.0
        };
        let (iid, orf) = (mse(frequencies), mse(orthogonal_frequencies));
        eprintln!("ORF {orf:.3e}, i.i.d. {iid:.3e}");
        assert!(orf < 0.8 * iid, "ORF {orf:.3e}, i.i.d. {iid:.3e}");
    }
}
