"""Policies as ONNX: export from stable-baselines3, run with ONNX Runtime (no torch needed).

A policy file takes `obs` [N, obs_dim] (raw observations) and returns `act` [N, act_dim], the
deterministic action: the actor's mean, tanh-squashed and rescaled to the action bounds, exactly
what SB3's `predict(obs, deterministic=True)` returns. SAC policies also return `mean` and
`log_std` (pre-tanh Gaussian), so that rollouts can sample from the stochastic policy as D4RL's
data collection did: a = rescale(tanh(mean + exp(log_std) * eps)).

The graph is written straight from the actor's weights with onnx.helper (Gemm, Relu, Tanh),
which keeps the export independent of torch's ONNX exporter.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

OPSET = 17
IR_VERSION = 8


def _mlp_nodes(modules, x: str, prefix: str, inits: list, nodes: list) -> str:
    """Append nodes for a torch Sequential of Linear/ReLU/Tanh layers; return the output name."""
    import torch.nn as nn
    from onnx import helper, numpy_helper

    for i, m in enumerate(modules):
        name = f"{prefix}{i}"
        if isinstance(m, nn.Linear):
            w = m.weight.detach().cpu().numpy().astype(np.float32)
            b = m.bias.detach().cpu().numpy().astype(np.float32)
            inits += [numpy_helper.from_array(w, f"{name}.W"), numpy_helper.from_array(b, f"{name}.b")]
            nodes.append(helper.make_node("Gemm", [x, f"{name}.W", f"{name}.b"], [name], transB=1))
        elif isinstance(m, nn.ReLU):
            nodes.append(helper.make_node("Relu", [x], [name]))
        elif isinstance(m, nn.Tanh):
            nodes.append(helper.make_node("Tanh", [x], [name]))
        elif isinstance(m, nn.Flatten | nn.Identity):
            continue
        else:
            raise TypeError(f"cannot export layer {type(m).__name__} (only Linear, ReLU, Tanh)")
        x = name
    return x


def export_sb3(model, path: Path, metadata: dict | None = None) -> Path:
    """Write an SB3 SAC or TD3 actor as an ONNX policy; returns the path."""
    import onnx
    import torch.nn as nn
    from onnx import TensorProto, helper, numpy_helper

    space = model.action_space
    low = np.asarray(space.low, np.float32)
    high = np.asarray(space.high, np.float32)
    obs_dim = int(np.prod(model.observation_space.shape))
    act_dim = int(np.prod(space.shape))
    actor = model.policy.actor
    if getattr(model.policy, "normalize_images", False) and len(model.observation_space.shape) > 1:
        raise TypeError("image observations are not supported")
    inits, nodes, outputs = [], [], []
    algo = type(model).__name__
    if hasattr(actor, "latent_pi"):  # SAC
        latent = _mlp_nodes(list(actor.latent_pi), "obs", "pi", inits, nodes)
        mean = _mlp_nodes([actor.mu], latent, "mu", inits, nodes)
        log_std = _mlp_nodes([actor.log_std], latent, "ls", inits, nodes)
        nodes.append(helper.make_node("Identity", [mean], ["mean"]))
        # SB3 clamps log_std to [-20, 2] before sampling.
        lo = numpy_helper.from_array(np.array(-20.0, np.float32), "ls_min")
        hi = numpy_helper.from_array(np.array(2.0, np.float32), "ls_max")
        inits += [lo, hi]
        nodes.append(helper.make_node("Clip", [log_std, "ls_min", "ls_max"], ["log_std"]))
        nodes.append(helper.make_node("Tanh", [mean], ["squashed"]))
        outputs += ["mean", "log_std"]
        squashed = "squashed"
    elif isinstance(getattr(actor, "mu", None), nn.Sequential):  # TD3 / DDPG: mu ends in Tanh
        squashed = _mlp_nodes(list(actor.mu), "obs", "mu", inits, nodes)
    else:
        raise TypeError(f"unsupported actor {type(actor).__name__}")
    # SB3's unscale_action: low + 0.5 * (a + 1) * (high - low), then clip to the bounds.
    scale = numpy_helper.from_array(0.5 * (high - low), "act_scale")
    centre = numpy_helper.from_array(low + 0.5 * (high - low), "act_centre")
    lo_b = numpy_helper.from_array(low, "act_low")
    hi_b = numpy_helper.from_array(high, "act_high")
    inits += [scale, centre, lo_b, hi_b]
    nodes += [
        helper.make_node("Mul", [squashed, "act_scale"], ["scaled"]),
        helper.make_node("Add", ["scaled", "act_centre"], ["unclipped"]),
        helper.make_node("Max", ["unclipped", "act_low"], ["lower_clipped"]),
        helper.make_node("Min", ["lower_clipped", "act_high"], ["act"]),
    ]
    outputs = ["act"] + outputs
    graph = helper.make_graph(
        nodes,
        f"{algo}-actor",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["N", obs_dim])],
        [helper.make_tensor_value_info(o, TensorProto.FLOAT, ["N", act_dim]) for o in outputs],
        initializer=inits,
    )
    m = helper.make_model(graph, producer_name="sapa-filter-eval", opset_imports=[helper.make_opsetid("", OPSET)])
    m.ir_version = IR_VERSION
    meta = {"algo": algo, "obs_dim": obs_dim, "act_dim": act_dim,
            "action_low": low.tolist(), "action_high": high.tolist()} | (metadata or {})
    for k, v in meta.items():
        entry = m.metadata_props.add()
        entry.key, entry.value = k, v if isinstance(v, str) else json.dumps(v)
    onnx.checker.check_model(m)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    onnx.save(m, tmp)
    tmp.replace(path)
    return path


class OnnxPolicy:
    """An exported policy run with ONNX Runtime on one intra-op thread (deterministic, cheap)."""

    def __init__(self, path: Path, threads: int = 1):
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        self.path = Path(path)
        self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        self.outputs = [o.name for o in self.session.get_outputs()]
        meta = self.session.get_modelmeta().custom_metadata_map
        self.metadata = {k: _maybe_json(v) for k, v in meta.items()}
        self.low = np.asarray(self.metadata["action_low"], np.float32)
        self.high = np.asarray(self.metadata["action_high"], np.float32)
        self.stochastic_capable = "log_std" in self.outputs

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, np.float32).reshape(-1, self.session.get_inputs()[0].shape[1])
        return self.session.run(["act"], {"obs": obs})[0]

    def act(self, obs: np.ndarray, eps: np.ndarray | None = None, noise: float = 0.0) -> np.ndarray:
        """The deterministic action when eps is None. With eps (standard normal, [N, act_dim],
        drawn by the caller so that each episode keeps its own random stream): a sample from the
        SAC Gaussian when the file has one and noise == 0, else the deterministic action plus
        eps * noise * half-range. Always clipped to the action bounds."""
        obs = np.asarray(obs, np.float32).reshape(len(obs), -1)
        if eps is None:
            return self(obs)
        if self.stochastic_capable and noise == 0.0:
            mean, log_std = self.session.run(["mean", "log_std"], {"obs": obs})
            a = np.tanh(mean + np.exp(log_std) * eps)
            a = self.low + 0.5 * (a + 1.0) * (self.high - self.low)
        else:
            a = self(obs) + eps * (noise * 0.5 * (self.high - self.low))
        return np.clip(a, self.low, self.high).astype(np.float32)


def _maybe_json(v: str):
    try:
        return json.loads(v)
    except (ValueError, TypeError):
        return v
