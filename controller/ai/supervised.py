"""The SPGD clone: the AI controller's own network trained by backprop to imitate a recorded SPGD run.

What it answers: how much of SPGD's compensation a network fed this rig's PVA images can hold in
inference when it imitates SPGD's trajectory. It is a reference, not a bound: a behaviour clone
bounds nothing that training could reach (a J-trained network can beat it, and does on figure 9;
the classical centroid law beats it on figure 10); only a proof or an oracle bounds that.

Data: the APPLY frames of an SPGD run (PVA image I_t, the applied control x_t in the AI's
coordinates, J_t), exactly the inputs the network gets online (section 2.2: image, J,
u_{t-1}). Target: the control SPGD applied ``horizon`` steps later, x_{t+h}: where SPGD
went from this state (the "settled" control; h = 1 is the next control, mostly the
perturbation noise of one SPGD step). The network's output U(I_t, x_t, J_t) is fitted to it,
so in inference x_{t+1} = U(I_t, x_t, J_t) jumps to where SPGD would have been h steps on.

Training (one epoch = one pass over the frames in non-overlapping sequences): AdamW (decoupled
weight decay) on the mean squared error of U against x_{t+h}, each
mode normalized by the spread of the increments x_{t+h} - x_t (increment output) or of the
controls (absolute output) over the training frames; sequences of
``sequence`` steps from a zero GRU state, the running standardizers observing the training
batches. Early stopping: the last ``validation`` fraction of the training frames is not
trained on; the weights of the epoch with the lowest validation loss are kept (without it
the ~5e5-weight network memorizes a few thousand strongly correlated frames: held-out R^2
below -1 after two epochs). The last ``holdout`` fraction of the run (in time) is held out
entirely: R^2 per mode on it of the increments x_{t+h} - x_t (what the image has to tell) and of
the controls x_{t+h} themselves (what the network reproduces, its own input x_t included).
"""

from __future__ import annotations

import time

import numpy as np
import torch


def _r2(predicted: np.ndarray, target: np.ndarray) -> np.ndarray:
    var = target.var(axis=0)
    return 1.0 - ((predicted - target) ** 2).mean(axis=0) / np.where(var > 0, var, 1.0)


def supervised_fit(
    controller,
    images: np.ndarray,
    controls: np.ndarray,
    metrics: np.ndarray,
    *,
    horizon: int = 50,
    epochs: int = 4,
    sequence: int = 16,
    batch: int = 16,
    learning_rate: float = 1e-3,
    weight_decay: float = 1e-3,
    holdout: float = 0.25,
    validation: float = 0.15,
    seed: int = 0,
    tilt_map: np.ndarray | None = None,
) -> dict:
    """Fit the (reset) AI controller's network to a recorded run; returns R^2 and the loss history.

    ``images`` (n, H, W) raw sensor frames, ``controls`` (n, D) applied controls in the
    controller's coordinates (``controller.space.from_rig``), ``metrics`` (n,) J. The fitted
    weights stay in the controller (its learner's network), ready for inference. ``tilt_map``
    (D, 2; ControlSpace.tilt_map) adds the R^2 of the increments' Zernike tilts.
    """
    learner = controller.learner
    if learner is None:
        raise RuntimeError("reset the controller on the rig description before fitting")
    network = learner.network
    n = len(images) - horizon
    if n < 4 * sequence:
        raise ValueError(f"{len(images)} frames are too few for horizon {horizon} and sequences of {sequence}")
    device, dtype = learner.device, learner.dtype
    peak = images.reshape(len(images), -1).max(axis=1)
    norm = images / np.maximum(peak, np.finfo(np.float32).tiny)[:, None, None] if learner.image_norm == "peak" \
        else images
    img = torch.as_tensor(np.ascontiguousarray(norm[:, None], dtype=np.float32), device=device, dtype=dtype)
    k = controls.shape[1]
    extra_np = np.zeros((len(images), network.spec.num_extra_inputs), dtype=np.float32)
    extra_np[:, 0] = metrics
    extra_np[:, 1 : 1 + k] = controls  # u_{t-1} of step t: the control the image I_t was taken under
    extra = torch.as_tensor(extra_np, device=device, dtype=dtype)
    target = torch.as_tensor(controls[horizon:], device=device, dtype=dtype)
    increment = controls[horizon:] - controls[:n]
    split = int(n * (1.0 - holdout))
    fit_end = int(split * (1.0 - validation))
    # Non-overlapping sequences, shifted by a random offset each epoch: one epoch is one pass over the frames.
    starts_train = np.arange(0, fit_end - 2 * sequence, sequence)
    starts_val = np.arange(fit_end, split - sequence, sequence)
    starts_test = np.arange(split, n - sequence, sequence)
    if starts_train.size < 1 or starts_val.size < 1 or starts_test.size < 1:
        raise ValueError(f"{len(images)} frames are too few to split for training, validation and hold-out")
    # The loss's per-mode scale: the increments' spread for an increment output (the identity is built
    # in, the network learns the change), the controls' spread for an absolute one (it must also carry
    # x_t through; measured against the tiny increments that error swamps everything).
    spread = increment[:fit_end] if network.spec.output == "increment" else controls[:fit_end]
    scale = torch.as_tensor(spread.std(axis=0) + 1e-12, device=device, dtype=dtype)
    optimizer = torch.optim.AdamW(network.parameters(), lr=learning_rate, weight_decay=weight_decay)
    offsets = torch.arange(sequence, device=device)
    rng = np.random.default_rng(seed)

    def run(starts: np.ndarray, grad: bool) -> tuple[torch.Tensor, torch.Tensor]:
        index = (torch.as_tensor(starts, device=device)[None, :] + offsets[:, None])  # (L, B)
        with torch.set_grad_enabled(grad):
            out = network.sequences(img[index], extra[index], observe=grad)
        return out, index

    def loss_of(starts: np.ndarray) -> float:
        total = 0.0
        with torch.no_grad():
            for b in range(0, starts.size, 64):
                out, index = run(starts[b : b + 64], False)
                total += float(((out - target[index]) / scale).square().mean()) * index.shape[1]
        return total / starts.size

    history, validation_loss = [], []
    best = (loss_of(starts_val), 0, {k: v.clone() for k, v in network.state_dict().items()})
    validation_loss.append(best[0])
    t0 = time.perf_counter()
    for epoch in range(epochs):
        order = rng.permutation(starts_train + int(rng.integers(sequence)))
        total = 0.0
        for b in range(0, order.size, batch):
            out, index = run(order[b : b + batch], True)
            loss = ((out - target[index]) / scale).square().mean()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            total += float(loss.detach()) * index.shape[1]
        history.append(total / order.size)
        validation_loss.append(loss_of(starts_val))
        if validation_loss[-1] < best[0]:
            best = (validation_loss[-1], epoch + 1, {k: v.clone() for k, v in network.state_dict().items()})
    network.load_state_dict(best[2])

    def r2(starts: np.ndarray) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
        preds, targets, inputs = [], [], []
        with torch.no_grad():
            for b in range(0, starts.size, 64):
                out, index = run(starts[b : b + 64], False)
                preds.append(out.reshape(-1, k).cpu().numpy().astype(np.float64))
                rows = index.cpu().numpy().reshape(-1)
                targets.append(controls[rows + horizon])
                inputs.append(controls[rows])
        p, t, x = np.concatenate(preds), np.concatenate(targets), np.concatenate(inputs)
        tilt = _r2((p - x) @ tilt_map, (t - x) @ tilt_map) if tilt_map is not None else None
        return _r2(p - x, t - x), tilt, _r2(p, t)

    r2_test, tilt_test, control_test = r2(starts_test)
    r2_train, tilt_train, control_train = r2(np.arange(0, fit_end - sequence, sequence))
    out = {
        "frames": int(len(images)), "horizon": horizon, "epochs": epochs, "sequence": sequence, "batch": batch,
        "learning_rate": learning_rate, "weight_decay": weight_decay, "holdout": holdout, "validation": validation,
        "train_frames": fit_end, "loss": history, "validation_loss": validation_loss, "best_epoch": best[1],
        "r2_train": r2_train.tolist(), "r2_holdout": r2_test.tolist(),
        "r2_control_train": control_train.tolist(), "r2_control_holdout": control_test.tolist(),
        "fit_s": time.perf_counter() - t0,
    }
    if tilt_test is not None:
        out["r2_holdout_tilt"] = tilt_test.tolist()
        out["r2_train_tilt"] = tilt_train.tolist()
    return out
