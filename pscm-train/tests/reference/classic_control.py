"""Reference replays of the built-in environments, computed from the published equations
(Gymnasium's Pendulum-v1 and CartPole-v1 source, the latter with a continuous force
10*clip(a, -1, 1)) with the standard library only. The Rust unit tests of
pscm-train/src/control/{pendulum,cartpole}.rs hold the numbers this prints.

    python3 pscm-train/tests/reference/classic_control.py
"""
import math


def clip(x, lo, hi):
    return min(max(x, lo), hi)


def pendulum():
    g, m, l, dt, max_speed, max_torque = 10.0, 1.0, 1.0, 0.05, 8.0, 2.0
    th, thdot = 2.0, -0.5
    ret = 0.0
    for t in range(100):
        u = clip(2.5 * math.sin(0.3 * t), -max_torque, max_torque)
        norm = ((th + math.pi) % (2 * math.pi)) - math.pi
        ret -= norm ** 2 + 0.1 * thdot ** 2 + 0.001 * u ** 2
        thdot = clip(thdot + (3 * g / (2 * l) * math.sin(th) + 3.0 / (m * l ** 2) * u) * dt,
                     -max_speed, max_speed)
        th = th + thdot * dt
    print("pendulum state after 100 steps:", repr(th), repr(thdot), "return:", repr(ret))


def cartpole():
    gravity, masscart, masspole, length, force_mag, tau = 9.8, 1.0, 0.1, 0.5, 10.0, 0.02
    total_mass = masspole + masscart
    polemass_length = masspole * length
    theta_threshold = 12 * 2 * math.pi / 360
    x, x_dot, theta, theta_dot = 0.01, -0.02, 0.03, 0.04
    for t in range(200):
        force = force_mag * clip(1.5 * math.sin(0.9 * t) - 0.02, -1.0, 1.0)
        costheta, sintheta = math.cos(theta), math.sin(theta)
        temp = (force + polemass_length * theta_dot ** 2 * sintheta) / total_mass
        thetaacc = (gravity * sintheta - costheta * temp) / (
            length * (4.0 / 3.0 - masspole * costheta ** 2 / total_mass))
        xacc = temp - polemass_length * thetaacc * costheta / total_mass
        x, x_dot = x + tau * x_dot, x_dot + tau * xacc
        theta, theta_dot = theta + tau * theta_dot, theta_dot + tau * thetaacc
        if x < -2.4 or x > 2.4 or theta < -theta_threshold or theta > theta_threshold:
            print("cartpole terminated after", t + 1, "steps")
            break
    print("cartpole state:", repr(x), repr(x_dot), repr(theta), repr(theta_dot))


pendulum()
cartpole()
