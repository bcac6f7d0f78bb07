//! Control (docs/algorithm.md §9): environments that show positions only, so that a policy needs
//! a filter; the exploration that collects the trajectories a PSCM is first fitted on; and
//! RPSP — a reactive policy over the PSCM's predictive state, trained with TRPO — beside its
//! finite-memory and GRU baselines.
//!
//! Environments:
//! - [`mod@env`]: the [`Environment`] trait and the checked view [`Env`] every caller uses;
//! - [`pendulum`], [`cartpole`]: the built-in systems, written in Rust after Gymnasium's;
//! - [`adapter`]: the Python adapter process (spawn, line protocol, timeouts, process group);
//! - [`gym`]: Gymnasium (MuJoCo) environments, each served by an adapter;
//! - [`args`]: the flags that choose an environment (`--env`, `--observe`, `--python`);
//! - [`speed`]: steps per second, for the benchmark table.
//!
//! Learning a policy:
//! - [`explore`]: exploration policies and trajectory collection;
//! - [`observe`]: what a policy sees — a window of recent observations, or the PSCM state;
//! - [`distributions`]: the diagonal Gaussian (log-density, KL) and what TRPO needs of a policy;
//! - [`policy`], [`gru_policy`]: the MLP and GRU Gaussian policies, derivatives by hand;
//! - [`rollout`]: sampling a batch of episodes;
//! - [`advantage`]: the value baseline and generalised advantage estimation;
//! - [`trpo`]: the trust-region step;
//! - [`settings`]: the methods, the policy input and every setting of a run;
//! - [`pscm_update`]: RPSP's update of the PSCM, prediction and policy-gradient loss by BPTT;
//! - [`rpsp`]: the training loop of every method;
//! - [`report`]: returns per iteration over seeds, for the table and the plots;
//! - [`agent`]: a trained agent as files, and its policy as the device runs it.

pub mod adapter;
pub mod advantage;
pub mod agent;
pub mod args;
pub mod cartpole;
pub mod distributions;
pub mod env;
pub mod explore;
pub mod gru_policy;
pub mod gym;
pub mod observe;
pub mod pendulum;
pub mod policy;
pub mod pscm_update;
pub mod report;
pub mod rollout;
pub mod rpsp;
pub mod settings;
pub mod speed;
pub mod trpo;

pub use env::{Env, EnvError, Environment, Spec, Transition};

/// The built-in environments' names, as `--env` takes them.
pub const BUILT_IN: [&str; 2] = ["pendulum", "cartpole"];

/// Opens the environment `name` — `pendulum`, `cartpole` or `gym:ID` (a Gymnasium id) —
/// observing `observe` (indices of its full observation) or its positions-only default.
pub fn open(
    name: &str,
    observe: Option<&[usize]>,
    adapter: &adapter::AdapterOptions,
) -> Result<Env, EnvError> {
    let inner: Box<dyn Environment> = match name {
        "pendulum" => Box::new(pendulum::Pendulum::default()),
        "cartpole" => Box::new(cartpole::CartPole::default()),
        _ => match name.strip_prefix("gym:") {
            Some(id) if !id.is_empty() => Box::new(gym::GymEnv::open(id, adapter)?),
            _ => return Err(EnvError::Unknown(name.into())),
        },
    };
    Env::new(inner, observe)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_select_environments_and_unknown_ones_list_the_choices() {
        let opts = adapter::AdapterOptions::default();
        assert_eq!(open("pendulum", None, &opts).unwrap().spec().obs_dim, 2);
        let cp = open("cartpole", Some(&[0, 1, 2, 3]), &opts).unwrap();
        assert_eq!(cp.spec().obs_dim, 4);
        for bad in ["Pendulum", "gym:", "mujoco:Swimmer-v5"] {
            let e = open(bad, None, &opts).err().unwrap();
            assert!(
                e.to_string()
                    .contains("expected pendulum, cartpole or gym:NAME"),
                "{e}"
            );
        }
    }
}
