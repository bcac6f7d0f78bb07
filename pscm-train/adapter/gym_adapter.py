"""pscm Gymnasium adapter: serves one Gymnasium environment to pscm-train over stdin/stdout.

The protocol is PROTOCOL.md beside this file: one JSON object per line each way. pscm-train
embeds this file and runs it as `python -u -c <source>`; it can also be run by hand to try
the protocol:  python3 gym_adapter.py  (then type {"op": "make", "env": "Swimmer-v5"}).
Standard library and the packages of requirements.txt only; Python 3.8 or newer.
"""
import json
import math
import platform
import sys
import time

PROTOCOL = 1

# The protocol owns the real stdout; anything a library prints goes to stderr.
_proto = sys.stdout
sys.stdout = sys.stderr


def send(msg):
    _proto.write(json.dumps(msg, allow_nan=False) + "\n")
    _proto.flush()


def error(exc, **extra):
    send(dict(error="%s: %s" % (type(exc).__name__, exc), **extra))


def missing_module(exc):
    """The top-level package an ImportError (or Gymnasium's DependencyNotInstalled) names."""
    name = getattr(exc, "name", None)
    if name:
        return name.split(".")[0]
    text = str(exc)
    for pkg in ("mujoco", "box2d", "pygame"):
        if pkg in text.lower():
            return pkg
    return None


def bounds(values):
    """A bound list for JSON: infinite entries as null."""
    return [float(v) if math.isfinite(v) else None for v in values]


def floats(values, what):
    out = [float(v) for v in values]
    if not all(math.isfinite(v) for v in out):
        raise ValueError("the environment returned a non-finite %s: %r" % (what, out))
    return out


def main():
    try:
        import gymnasium as gym
        import numpy as np
    except ImportError as exc:
        send(dict(pscm_adapter=PROTOCOL, error="ImportError: %s" % exc,
                  missing=missing_module(exc) or "gymnasium"))
        return 1
    send(dict(pscm_adapter=PROTOCOL, python=platform.python_version(),
              gymnasium=gym.__version__, numpy=np.__version__))

    env = None
    for line in sys.stdin:
        line = line.strip()
        if not line:
            continue
        try:
            msg = json.loads(line)
            op = msg.get("op")
            if op == "make":
                try:
                    env = gym.make(msg["env"], **msg.get("kwargs", {}))
                except Exception as exc:  # noqa: BLE001 - reported to the parent
                    missing = None
                    if isinstance(exc, ImportError) or type(exc).__name__ == "DependencyNotInstalled":
                        missing = missing_module(exc)
                    error(exc, missing=missing)
                    continue
                if not isinstance(env.action_space, gym.spaces.Box):
                    raise ValueError("the action space %s is not continuous (a Box); pscm "
                                     "drives continuous actions only" % env.action_space)
                if not isinstance(env.observation_space, gym.spaces.Box):
                    raise ValueError("the observation space %s is not a Box"
                                     % env.observation_space)
                versions = {}
                try:
                    import mujoco
                    versions["mujoco"] = mujoco.__version__
                except ImportError:
                    pass
                send(dict(ok="make",
                          obs_dim=int(np.prod(env.observation_space.shape)),
                          act_dim=int(np.prod(env.action_space.shape)),
                          act_low=bounds(env.action_space.low.ravel()),
                          act_high=bounds(env.action_space.high.ravel()),
                          max_episode_steps=env.spec.max_episode_steps if env.spec else None,
                          versions=versions))
            elif op == "reset":
                obs, _ = env.reset(seed=int(msg["seed"]))
                send(dict(obs=floats(np.ravel(obs), "observation")))
            elif op == "step":
                action = np.asarray(msg["action"], dtype=np.float64).reshape(env.action_space.shape)
                obs, reward, terminated, truncated, _ = env.step(action)
                send(dict(obs=floats(np.ravel(obs), "observation"),
                          reward=floats([reward], "reward")[0],
                          terminated=bool(terminated), truncated=bool(truncated)))
            elif op == "bench":
                # The same environment stepped inside Python with uniform random actions:
                # the reference the adapter's overhead is measured against.
                steps = int(msg["steps"])
                rng = np.random.default_rng(int(msg["seed"]))
                low, high = env.action_space.low, env.action_space.high
                env.reset(seed=int(msg["seed"]))
                start = time.perf_counter()
                for _ in range(steps):
                    _, _, terminated, truncated, _ = env.step(rng.uniform(low, high))
                    if terminated or truncated:
                        env.reset()
                send(dict(steps=steps, seconds=time.perf_counter() - start))
            elif op == "close":
                send(dict(ok="close"))
                break
            else:
                raise ValueError("unknown op %r" % (op,))
        except Exception as exc:  # noqa: BLE001 - every failure goes back as a message
            error(exc)
    if env is not None:
        env.close()
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except KeyboardInterrupt:
        sys.exit(130)
    except BrokenPipeError:
        sys.exit(141)
