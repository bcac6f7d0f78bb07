//! The simulated controller firmware: built on `pscm-core` only. It boots from a blob in a
//! simulated flash region within a RAM budget, and each tick reads a sample, checks it, runs
//! one `step` and, when asked, a k-step forecast for the planned actions — or, for an agent's
//! blob, the policy's next action (`act`), closing the loop on the device.
//!
//! Fault policy (the PSCM filter has no predict-only update: kernel Bayes rule needs o_t):
//! a tick whose observation is missing, non-finite, out of range or stuck, or whose action is
//! non-finite, is reported and skipped — the state is held unchanged and the loop continues.
//! A corrupted blob makes `boot` fail, so the firmware refuses to start.

use pscm_core::{Error, ModelRef, Real, State, blob, forecast, step};

/// State capacity of the simulated firmware (largest p and feature dimension).
pub const STATE_CAPACITY: usize = pscm_core::filter::HOST_STATE_CAPACITY;
/// Scratch capacity of the simulated firmware.
pub const SCRATCH_CAPACITY: usize = pscm_core::filter::HOST_SCRATCH_CAPACITY;
/// History capacity of the simulated firmware's linear path (the host reference's).
pub const HISTORY_CAPACITY: usize = pscm_core::filter::HOST_HISTORY_CAPACITY;
/// Identical observations in a row that make a sensor "stuck".
pub const STUCK_TICKS: usize = 5;
/// Largest observation or action dimension the firmware's fixed buffers hold.
pub const MAX_DIM: usize = 32;
/// Largest `k·d_o` or `k·d_a` (a forecast, a plan) the firmware's fixed buffers hold.
pub const MAX_FORECAST: usize = 512;

/// A sample-sized buffer: fixed capacity, no heap (firmware authors copy this loop).
type Sample<T> = heapless::Vec<T, MAX_DIM>;
/// The last two observations a policy may read, `[o_t, o_{t−1}]`.
type Recent = heapless::Vec<f32, { 2 * MAX_DIM }>;

/// Why a tick was skipped.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Fault {
    /// No observation arrived this tick.
    Dropped,
    /// The observation is NaN or ±inf at this coordinate.
    NonFinite(usize),
    /// The observation leaves the plausible range (training range widened by half) here.
    OutOfRange(usize),
    /// The observation has not changed for [`STUCK_TICKS`] ticks.
    Stuck,
    /// The action is NaN or ±inf.
    BadAction,
    /// The core refused the step (the state is unchanged).
    Core(Error),
}

impl Fault {
    /// A short name of the kind of fault (counts and CSV status columns).
    pub fn kind(&self) -> &'static str {
        match self {
            Fault::Dropped => "dropped",
            Fault::NonFinite(_) => "non-finite",
            Fault::OutOfRange(_) => "out-of-range",
            Fault::Stuck => "stuck",
            Fault::BadAction => "bad-action",
            Fault::Core(_) => "core",
        }
    }
}

impl std::fmt::Display for Fault {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Fault::Dropped => write!(f, "no observation arrived"),
            Fault::NonFinite(i) => write!(f, "observation {i} is NaN or infinite"),
            Fault::OutOfRange(i) => write!(
                f,
                "observation {i} leaves the plausible range (the training range widened by half)"
            ),
            Fault::Stuck => write!(f, "the observation has not changed for {STUCK_TICKS} ticks"),
            Fault::BadAction => write!(f, "the action is NaN or infinite"),
            Fault::Core(e) => write!(f, "the core refused the step: {e}"),
        }
    }
}

/// Why the firmware did not start.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum BootError {
    /// The blob is larger than the flash region.
    Flash {
        /// Blob bytes.
        needed: usize,
        /// Flash bytes.
        available: usize,
    },
    /// The model needs more RAM than the budget.
    Ram {
        /// Bytes the state and scratch need.
        needed: usize,
        /// The budget.
        available: usize,
    },
    /// The blob does not load.
    Blob(Error),
    /// A dimension exceeds the firmware's fixed buffers.
    Capacity {
        /// Which dimension.
        what: &'static str,
        /// The model's.
        needed: usize,
        /// The firmware's.
        available: usize,
    },
}

impl std::fmt::Display for BootError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            BootError::Flash { needed, available } => write!(
                f,
                "blob of {needed} bytes does not fit {available} bytes of flash"
            ),
            BootError::Ram { needed, available } => write!(
                f,
                "model needs {needed} bytes of RAM, the budget is {available}"
            ),
            BootError::Blob(e) => write!(f, "blob refused: {e}"),
            BootError::Capacity {
                what,
                needed,
                available,
            } => write!(
                f,
                "the model's {what} = {needed} exceeds the firmware's buffers ({available})"
            ),
        }
    }
}

/// A flash region of fixed size with the blob programmed at its start.
pub struct Flash {
    bytes: Vec<u8>,
    blob_len: usize,
}

impl Flash {
    /// Programs `blob` into a region of `capacity` bytes (the rest erased, 0xFF).
    pub fn program(capacity: usize, blob: &[u8]) -> Result<Flash, BootError> {
        if blob.len() > capacity {
            return Err(BootError::Flash {
                needed: blob.len(),
                available: capacity,
            });
        }
        let mut bytes = vec![0xFF; capacity];
        bytes[..blob.len()].copy_from_slice(blob);
        Ok(Flash {
            bytes,
            blob_len: blob.len(),
        })
    }

    /// The programmed blob, read in place.
    pub fn blob(&self) -> &[u8] {
        &self.bytes[..self.blob_len]
    }

    /// The whole region (for corrupting it in tests).
    pub fn bytes_mut(&mut self) -> &mut [u8] {
        &mut self.bytes
    }
}

/// RAM a model needs on the device in precision `S`: state vector capacity plus step scratch
/// (the figure `budget`, `export` and `tune` use).
pub use pscm_train::device::budget::ram_needed;

/// The controller firmware in precision `S` (`f32` on a device, [`crate::counted::Counted`]
/// to count operations). Every buffer has a fixed capacity: a tick allocates nothing.
pub struct Firmware<'a, S: Real> {
    model: ModelRef<'a>,
    state: Box<State<S, STATE_CAPACITY, SCRATCH_CAPACITY, HISTORY_CAPACITY>>,
    lo: Sample<f32>,
    hi: Sample<f32>,
    last_obs: Sample<f32>,
    /// The last observation the filter took (models of increments feed `o_t − level`).
    level: Option<Sample<f32>>,
    same: usize,
    /// `[o_t, o_{t−1}]` of the ticks taken (both o_0 after [`Firmware::begin_episode`]).
    recent: Recent,
    /// Ticks run.
    pub ticks: u64,
}

/// `xs` converted into a fixed-capacity buffer (`xs` fits: checked at boot).
fn convert<T: Copy, U, const N: usize>(xs: &[T], f: impl Fn(T) -> U) -> heapless::Vec<U, N> {
    xs.iter().take(N).map(|&x| f(x)).collect()
}

impl<'a, S: Real> Firmware<'a, S> {
    /// Loads the blob from flash and checks the RAM budget and the buffers; refuses to start
    /// on any error.
    pub fn boot(flash: &'a [u8], ram_budget: usize) -> Result<Self, BootError> {
        let model = blob::load(flash).map_err(BootError::Blob)?;
        let needed = ram_needed::<S>(&model);
        if needed > ram_budget {
            return Err(BootError::Ram {
                needed,
                available: ram_budget,
            });
        }
        let d = model.dims();
        for (what, needed, available) in [
            ("d_o", d.d_o, MAX_DIM),
            ("d_a", d.d_a, MAX_DIM),
            ("k·d_o", d.k * d.d_o, MAX_FORECAST),
            ("k·d_a", d.k * d.d_a, MAX_FORECAST),
        ] {
            if needed > available {
                return Err(BootError::Capacity {
                    what,
                    needed,
                    available,
                });
            }
        }
        let state = Box::new(State::initial(&model).map_err(BootError::Blob)?);
        let (mut lo, mut hi) = (Sample::new(), Sample::new());
        for i in 0..d.d_o {
            let (a, b) = model.observation_range::<f32>(i).unwrap_or((0.0, 0.0));
            let margin = 0.5 * (b - a).abs().max(1e-6);
            // Capacity checked above.
            let _ = (lo.push(a - margin), hi.push(b + margin));
        }
        let mut last_obs = Sample::new();
        last_obs.extend((0..d.d_o).map(|_| f32::NAN));
        Ok(Firmware {
            model,
            state,
            lo,
            hi,
            last_obs,
            level: None,
            same: 0,
            recent: (0..2 * d.d_o).map(|_| 0.0).collect(),
            ticks: 0,
        })
    }

    /// A new episode of the controlled system: the state back to q_0, the first observation
    /// o_0 (the one before any action) as both recent observations, the increment level and
    /// the stuck detector cleared. `o_0` must be finite and of length d_o.
    pub fn begin_episode(&mut self, o0: &[f32]) -> Result<(), Error> {
        let d = self.model.dims();
        if o0.len() != d.d_o {
            return Err(Error::InputLength {
                input: "first observation",
                expected: d.d_o,
                found: o0.len(),
            });
        }
        if let Some(index) = o0.iter().position(|o| !o.is_finite()) {
            return Err(Error::NonFinite {
                input: "first observation",
                index,
            });
        }
        *self.state = State::initial(&self.model)?;
        self.level = None;
        self.same = 0;
        self.last_obs.iter_mut().for_each(|o| *o = f32::NAN);
        self.recent = o0.iter().chain(o0).copied().collect();
        Ok(())
    }

    /// The policy's action at the current state, `clip(μ(q_t, o_t, o_{t−1}))`
    /// (`pscm_core::act`); a blob without a policy is `Error::NoPolicy`, and on any error
    /// `action` is left as it was.
    pub fn act(&self, action: &mut [f32]) -> Result<(), Error> {
        let d = self.model.dims();
        let n_recent = pscm_core::policy::recent_len(&self.model);
        let recent: heapless::Vec<S, { 2 * MAX_DIM }> =
            convert(&self.recent[..n_recent], S::from_f32);
        if action.len() != d.d_a {
            return Err(Error::InputLength {
                input: "action output",
                expected: d.d_a,
                found: action.len(),
            });
        }
        // d_a ≤ MAX_DIM: checked at boot.
        let mut a: Sample<S> = convert(action, |_| S::ZERO);
        pscm_core::act(&self.model, &self.state, &recent, &mut a)?;
        for (y, v) in action.iter_mut().zip(&a) {
            *y = v.to_f64() as f32;
        }
        Ok(())
    }

    /// The model the firmware runs.
    pub fn model(&self) -> &ModelRef<'a> {
        &self.model
    }

    /// The current state q.
    pub fn state(&self) -> &[S] {
        self.state.as_slice()
    }

    /// One control tick: checks the sample and updates the state, or reports the fault and
    /// holds the state.
    pub fn tick(&mut self, action: &[f32], obs: Option<&[f32]>) -> Result<(), Fault> {
        self.ticks += 1;
        let d = self.model.dims();
        if action.len() != d.d_a || action.iter().any(|a| !a.is_finite()) {
            return Err(Fault::BadAction);
        }
        let Some(obs) = obs else {
            return Err(Fault::Dropped);
        };
        if obs.len() != d.d_o {
            return Err(Fault::Core(Error::InputLength {
                input: "observation",
                expected: d.d_o,
                found: obs.len(),
            }));
        }
        if let Some(i) = obs.iter().position(|o| !o.is_finite()) {
            return Err(Fault::NonFinite(i));
        }
        // What the filter takes: the observation, or for a model of increments its change
        // since the last observation taken (0 at the first); the range check applies to it.
        let input: Sample<f32> = match (&self.level, self.model.increments()) {
            (Some(level), true) => obs.iter().zip(level).map(|(o, l)| o - l).collect(),
            (None, true) => obs.iter().map(|_| 0.0).collect(),
            (_, false) => convert(obs, |x| x),
        };
        if let Some(i) = (0..input.len()).find(|&i| input[i] < self.lo[i] || input[i] > self.hi[i])
        {
            return Err(Fault::OutOfRange(i));
        }
        let unchanged = obs
            .iter()
            .zip(&self.last_obs)
            .all(|(a, b)| a.to_bits() == b.to_bits());
        self.same = if unchanged { self.same + 1 } else { 0 };
        self.last_obs = convert(obs, |x| x);
        if self.same + 1 >= STUCK_TICKS {
            return Err(Fault::Stuck);
        }
        let a: Sample<S> = convert(action, S::from_f32);
        let o: Sample<S> = convert(&input, S::from_f32);
        step(&self.model, &mut self.state, &a, &o).map_err(Fault::Core)?;
        self.level = Some(convert(obs, |x| x));
        // [o_t, o_{t−1}] ← [obs, o_t]
        let d_o = d.d_o;
        self.recent.copy_within(0..d_o, d_o);
        self.recent[..d_o].copy_from_slice(obs);
        Ok(())
    }

    /// The k-step forecast for the planned actions (`k·d_a`), into `out` (`k·d_o`). A model
    /// of increments sums its forecasts onto the last observation taken (and needs one).
    pub fn forecast(&self, plan: &[f32], out: &mut [f32]) -> Result<(), Error> {
        let d = self.model.dims();
        for (input, expected, found) in [
            ("planned actions", d.k * d.d_a, plan.len()),
            ("forecast output", d.k * d.d_o, out.len()),
        ] {
            if found != expected {
                return Err(Error::InputLength {
                    input,
                    expected,
                    found,
                });
            }
        }
        let plan: heapless::Vec<S, MAX_FORECAST> = convert(plan, S::from_f32);
        let mut o: heapless::Vec<S, MAX_FORECAST> = out.iter().map(|_| S::ZERO).collect();
        forecast(&self.model, &self.state, &plan, &mut o)?;
        if self.model.increments() {
            let level = self.level.as_ref().ok_or(Error::InvalidParameter {
                name: "level (a model of increments forecasts after its first observation)",
            })?;
            let level: Sample<S> = convert(level, S::from_f32);
            pscm_core::increments::integrate(&level, &mut o);
        }
        for (y, v) in out.iter_mut().zip(&o) {
            *y = v.to_f64() as f32;
        }
        Ok(())
    }
}
