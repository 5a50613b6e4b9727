#!/usr/bin/env python3
"""Sim-to-sim: run an exported dynamite policy in MuJoCo.

Reads `policy.onnx` and `deploy.json` (`dynamite export --ckpt STEM --out DIR --mjcf`) and the
project's G1 as MJCF (`g1_12dof.xml` in the same directory, or `--mjcf FILE`: any G1 model
whose 12 leg joints carry the names of the spec, e.g. mjlab's `g1.xml` reduced to the legs),
and runs commanded walks with the spec's PD law, gains, decimation, action scale and clip, and
observation layout. Everything the deploy loop does comes from the spec, not from this file;
the walks' heading hold is training's heading controller (yaw rate = 0.5 x heading error,
clipped to the spec's yaw-rate range).

Per walk it prints: the time until a fall (or survival to the end), the mean forward velocity
in the heading frame, and the tracking error |command_xy - v_xy| averaged from t >= 2 s (the
project's evaluation measures the same).

Setup (not part of the project's build or CI):
    python3 -m venv .venv-sim2sim && . .venv-sim2sim/bin/activate
    pip install mujoco onnxruntime numpy
    cargo run --release -- export --ckpt docs/checkpoints/flat-mlp/best --out runs/flat-mlp-export --mjcf
    python3 tools/sim2sim_mujoco.py runs/flat-mlp-export --walks 5
"""

import argparse
import json
import math
import os
import sys

import numpy as np


def quat_rotate_inverse(q, v):
    """Rotates world vector v into the frame of unit quaternion q = (w, x, y, z)."""
    w, x, y, z = q
    # R^T v, with R the rotation matrix of q.
    r = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])
    return r.T @ v


def yaw_of(q):
    w, x, y, z = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


class Policy:
    """The exported graph, stepped as the spec's `model.step` and `model.on_reset` say."""

    def __init__(self, onnx_path, spec):
        import onnxruntime as ort

        self.session = ort.InferenceSession(onnx_path, providers=["CPUExecutionProvider"])
        self.model = spec["model"]
        self.kind = self.model["kind"]
        self.inputs = [t["name"] for t in self.model["inputs"]]
        self.act_dim = self.model["act_dim"]
        self.obs_dim = self.model["obs_dim"]
        self.history_len = self.model["history_len"]
        self.hidden = None
        if self.kind == "lstm":
            self.hidden = int(self.model["inputs"][2]["shape"][1])
        self.reset()

    def reset(self):
        self.prev_action = np.zeros(self.act_dim, dtype=np.float32)
        if self.hidden:
            self.h = np.zeros((1, self.hidden), dtype=np.float32)
            self.c = np.zeros((1, self.hidden), dtype=np.float32)
        self.tokens = []

    def act(self, obs):
        obs = obs.astype(np.float32)
        if self.kind == "mlp":
            out = self.session.run(None, {"obs": obs[None]})
        elif self.kind == "lstm":
            out = self.session.run(None, {
                "obs": obs[None], "prev_action": self.prev_action[None], "h_in": self.h, "c_in": self.c,
            })
            self.h, self.c = out[1], out[2]
        else:
            self.tokens.append((obs, self.prev_action.copy()))
            self.tokens = self.tokens[-self.history_len:]
            pad = self.history_len - len(self.tokens)
            obs_h = np.zeros((1, self.history_len, self.obs_dim), dtype=np.float32)
            act_h = np.zeros((1, self.history_len, self.act_dim), dtype=np.float32)
            mask = np.zeros((1, self.history_len), dtype=np.float32)
            for k, (o, a) in enumerate(self.tokens):
                obs_h[0, pad + k], act_h[0, pad + k], mask[0, pad + k] = o, a, 1.0
            out = self.session.run(None, {"obs_history": obs_h, "prev_action_history": act_h, "mask": mask})
        action = np.asarray(out[0][0], dtype=np.float32)
        self.prev_action = action
        return action


def run_walk(mujoco, model, data, policy, spec, command, seconds, min_height, max_tilt):
    joints = spec["joints"]
    names = [j["name"] + "_joint" for j in joints]
    qadr = [model.jnt_qposadr[model.joint(n).id] for n in names]
    vadr = [model.jnt_dofadr[model.joint(n).id] for n in names]
    missing = [j["name"] for j in joints if not _has_actuator(model, j["name"])]
    if missing:
        raise SystemExit(f"the MJCF has no torque actuator named {missing}: name one motor per joint as the spec does")
    act_ids = [model.actuator(j["name"]).id for j in joints]
    default = np.array([j["default_angle_rad"] for j in joints])
    kp = np.array([j["kp_nm_per_rad"] for j in joints])
    kd = np.array([j["kd_nm_s_per_rad"] for j in joints])
    effort = np.array([j["effort_limit_nm"] for j in joints])
    scale, clip = spec["action"]["scale"], spec["action"]["clip"]
    decimation = spec["control"]["decimation"]
    policy_dt = spec["control"]["policy_dt_s"]
    terms = {t["name"]: t["range"] for t in spec["observation"]["terms"]}

    mujoco.mj_resetData(model, data)
    data.qpos[qadr] = default
    mujoco.mj_forward(model, data)
    policy.reset()
    last_action = np.zeros(len(joints))
    heading = yaw_of(data.qpos[3:7])
    steps = int(round(seconds / policy_dt))
    fwd, errs, fell_at = [], [], None
    for step in range(steps):
        q = data.qpos[3:7].copy()
        lo, hi = spec["command"]["ang_vel_z_radps"]
        wz = float(np.clip(0.5 * wrap(heading - yaw_of(q)), lo, hi)) if command[2] is None else command[2]
        cmd = np.array([command[0], command[1], wz])
        obs = np.zeros(spec["observation"]["dim"])
        obs[slice(*terms["base_lin_vel"])] = quat_rotate_inverse(q, data.qvel[0:3])
        obs[slice(*terms["base_ang_vel"])] = data.qvel[3:6]
        obs[slice(*terms["projected_gravity"])] = quat_rotate_inverse(q, np.array([0.0, 0.0, -1.0]))
        obs[slice(*terms["command"])] = cmd
        obs[slice(*terms["joint_pos_rel"])] = data.qpos[qadr] - default
        obs[slice(*terms["joint_vel"])] = data.qvel[vadr]
        obs[slice(*terms["last_action"])] = last_action
        action = policy.act(obs)
        action = np.where(np.isfinite(action), action, 0.0)
        clipped = np.clip(action, -clip, clip)
        last_action = clipped
        target = default + scale * clipped
        for _ in range(decimation):
            tau = np.clip(kp * (target - data.qpos[qadr]) - kd * data.qvel[vadr], -effort, effort)
            data.ctrl[act_ids] = tau
            mujoco.mj_step(model, data)
        t = (step + 1) * policy_dt
        yaw = yaw_of(data.qpos[3:7])
        c, s = math.cos(yaw), math.sin(yaw)
        v = data.qvel[0:2]
        v_yaw = np.array([c * v[0] + s * v[1], -s * v[0] + c * v[1]])
        if t >= 2.0:
            fwd.append(v_yaw[0])
            errs.append(float(np.hypot(*(cmd[:2] - v_yaw))))
        g = quat_rotate_inverse(data.qpos[3:7], np.array([0.0, 0.0, -1.0]))
        tilt = math.acos(max(-1.0, min(1.0, -g[2])))
        if data.qpos[2] < min_height or tilt > max_tilt or not np.all(np.isfinite(data.qpos)):
            fell_at = t
            break
    return {
        "command": [command[0], command[1], "heading hold" if command[2] is None else command[2]],
        "survived_s": fell_at if fell_at is not None else seconds,
        "fell": fell_at is not None,
        "mean_forward_velocity": float(np.mean(fwd)) if fwd else float("nan"),
        "tracking_error_xy": float(np.mean(errs)) if errs else float("nan"),
    }


def _has_actuator(model, name):
    try:
        model.actuator(name)
        return True
    except KeyError:
        return False


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("export_dir", help="directory with policy.onnx and deploy.json")
    ap.add_argument("--mjcf", help="robot MJCF (default: g1_12dof.xml in export_dir)")
    ap.add_argument("--walks", type=int, default=5, help="commanded walks (forward speeds spread over the spec's range)")
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--min-height", type=float, default=0.5, help="fall: pelvis below this (m); the project's default")
    ap.add_argument("--max-tilt", type=float, default=1.0, help="fall: tilt beyond this (rad)")
    ap.add_argument("--json", help="also write the results here")
    args = ap.parse_args()
    import mujoco

    spec = json.load(open(os.path.join(args.export_dir, "deploy.json")))
    mjcf = args.mjcf or os.path.join(args.export_dir, "g1_12dof.xml")
    model = mujoco.MjModel.from_xml_path(mjcf)
    model.opt.timestep = spec["control"]["physics_dt_s"]
    data = mujoco.MjData(model)
    policy = Policy(os.path.join(args.export_dir, spec["model"]["onnx"]), spec)
    lo, hi = spec["command"]["lin_vel_x_mps"]
    speeds = [lo + (hi - lo) * (k + 1) / (args.walks + 1) for k in range(args.walks)]
    results = []
    for vx in speeds:
        r = run_walk(mujoco, model, data, policy, spec, (vx, 0.0, None), args.seconds, args.min_height, args.max_tilt)
        results.append(r)
        print(f"vx {vx:.2f} m/s: {'fell at' if r['fell'] else 'survived'} {r['survived_s']:.2f} s, "
              f"forward {r['mean_forward_velocity']:.3f} m/s, tracking error {r['tracking_error_xy']:.3f} m/s")
    survived = sum(not r["fell"] for r in results)
    errs = [r["tracking_error_xy"] for r in results if not math.isnan(r["tracking_error_xy"])]
    print(f"{survived}/{len(results)} walks survived {args.seconds:.0f} s; "
          f"mean tracking error {np.mean(errs) if errs else float('nan'):.3f} m/s")
    if args.json:
        json.dump({"checkpoint": spec["checkpoint"], "walks": results}, open(args.json, "w"), indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
