"""Train the residual model on dataset.py's CSVs and export it to ONNX (models/residual/).

Model: an ensemble of shallow MLPs (input standardisation, two hidden ReLU layers, two outputs:
the residual mu (cm) and a softplus sigma s (cm)), each member trained on a tree-wise bootstrap of
the training trees. Loss: a Huber loss of mu against r = tape DBH - uncorrected DBH, plus the
Gaussian negative log-likelihood of r around the (detached) mu with variance b^2 + s^2, where b is
the observation's own budget sigma (sigma_dbh_cm): s is what the correction adds to the budget.
Every tree weighs the same, its observations by their share in its fused DBH (tree_weights).
The ensemble exported:
mu = mean of the members, sigma^2 = mean s^2 + variance of the mus.

Split: tree-wise; whole recordings (--test runs, new forests) are held out for the model card's
table, and within the training runs a tenth of the trees stop the training early.

    python models/residual/train.py /tmp/residual_data --test fixed_s104 ... \
        --out models/residual/residual.onnx --report models/residual/metrics.json
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np
import torch
from torch import nn

from edge.measure.correction import INPUTS, model_inputs

HIDDEN = 32


def load(data_dir: Path) -> dict[str, np.ndarray]:
    """Arrays of all observations in data_dir/*.csv: x (n, len(INPUTS)), r (cm), b (cm), dbh,
    circle, true (cm), run and tree group keys."""
    xs, r, b, br, dbh, circ, true, runs, trees = [], [], [], [], [], [], [], [], []
    for path in sorted(data_dir.glob("*.csv")):
        with path.open() as fh:
            for row in csv.DictReader(fh):
                f = {k: float(v) if v not in ("", None) else float("nan")
                     for k, v in row.items() if k != "run"}
                d = f["dbh_cm"]
                xs.append(model_inputs(d, f))
                r.append(f["true_dbh_cm"] - d)
                b.append(f["sigma_dbh_cm"])
                br.append(f.get("sigma_random_cm", f["sigma_dbh_cm"]))
                dbh.append(d)
                circ.append(f["circle_fit_dbh_cm"])
                true.append(f["true_dbh_cm"])
                runs.append(row["run"])
                trees.append(f"{row['run']}/{int(f['tree_id'])}")
    return {"x": np.array(xs, np.float32), "r": np.array(r), "b": np.array(b),
            "b_random": np.array(br),
            "dbh": np.array(dbh), "circle": np.array(circ), "true": np.array(true),
            "run": np.array(runs), "tree": np.array(trees)}


class Member(nn.Module):
    """Standardise -> Linear-ReLU-Linear-ReLU -> (mu cm, s cm)."""

    def __init__(self, mean: np.ndarray, std: np.ndarray) -> None:
        super().__init__()
        self.register_buffer("mean", torch.tensor(mean, dtype=torch.float32))
        self.register_buffer("std", torch.tensor(std, dtype=torch.float32))
        self.net = nn.Sequential(nn.Linear(len(mean), HIDDEN), nn.ReLU(),
                                 nn.Linear(HIDDEN, HIDDEN), nn.ReLU(), nn.Linear(HIDDEN, 2))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.net((x - self.mean) / self.std)
        return out[:, 0], nn.functional.softplus(out[:, 1]) + 0.01


class Ensemble(nn.Module):
    """The exported graph: x (n, len(INPUTS)) -> residual_cm (n,), sigma_cm (n,)."""

    def __init__(self, members: list[Member]) -> None:
        super().__init__()
        self.members = nn.ModuleList(members)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mus, ss = zip(*(m(x) for m in self.members), strict=True)
        mu = torch.stack(mus).mean(0)
        var = (torch.stack(ss) ** 2).mean(0) + torch.stack(mus).var(0, unbiased=False)
        return mu, torch.sqrt(var)


HUBER_CM = 2.0  # the residual head's loss: Huber, quadratic within this (cm), robust beyond


def nll(mu, s, r, b, w) -> torch.Tensor:
    """Gaussian negative log-likelihood of r ~ N(mu, b^2 + s^2), weighted."""
    v = b**2 + s**2
    return (w * (0.5 * torch.log(v) + 0.5 * (r - mu) ** 2 / v)).sum() / w.sum()


def loss_fn(mu, s, r, b, w) -> torch.Tensor:
    """The residual head learns the residual (Huber, every observation of its tree's weight alike,
    as the tape compares them); the sigma head the Gaussian NLL of what is left around it (mu
    detached), so a noisy observation's budget b does not bend the mean."""
    huber = nn.functional.huber_loss(mu, r, reduction="none", delta=HUBER_CM)
    return (w * huber).sum() / w.sum() + nll(mu.detach(), s, r, b, w)


def tree_weights(trees: np.ndarray, sigma_random: np.ndarray) -> np.ndarray:
    """Each observation's share in its tree's fused DBH (inverse random variance, as the fusion
    weighs them): every tree sums to 1, and the observations that make the inventory count most."""
    _, inv = np.unique(trees, return_inverse=True)
    w = 1.0 / np.maximum(sigma_random, 1e-3) ** 2
    return w / np.bincount(inv, weights=w)[inv]


def train_member(d: dict[str, np.ndarray], idx: np.ndarray, rng: np.random.Generator,
                 epochs: int) -> Member:
    """One member on a tree-wise bootstrap of the observations idx, early-stopped on a tenth of
    its trees held out."""
    trees = np.unique(d["tree"][idx])
    val_trees = rng.choice(trees, size=max(1, len(trees) // 10), replace=False)
    fit_trees = np.setdiff1d(trees, val_trees)
    boot = rng.choice(fit_trees, size=len(fit_trees), replace=True)
    mult = dict(zip(*np.unique(boot, return_counts=True), strict=True))
    in_fit = idx[np.isin(d["tree"][idx], fit_trees)]
    in_val = idx[np.isin(d["tree"][idx], val_trees)]
    w_fit = tree_weights(d["tree"][in_fit], d["b_random"][in_fit]) * np.array(
        [mult.get(t, 0) for t in d["tree"][in_fit]])
    keep = w_fit > 0
    in_fit, w_fit = in_fit[keep], w_fit[keep]
    x = d["x"][in_fit]
    mean, std = x.mean(0), x.std(0)
    std = np.where(std > 1e-6, std, 1.0)
    model = Member(mean, std)
    t = {k: torch.tensor(d[k][in_fit], dtype=torch.float32) for k in ("x", "r", "b")}
    tw = torch.tensor(w_fit, dtype=torch.float32)
    v = {k: torch.tensor(d[k][in_val], dtype=torch.float32) for k in ("x", "r", "b")}
    vw = torch.tensor(tree_weights(d["tree"][in_val], d["b_random"][in_val]),
                      dtype=torch.float32)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3, weight_decay=1e-4)
    best, best_state, patience = np.inf, None, 0
    n = len(in_fit)
    for _ in range(epochs):
        model.train()
        perm = torch.randperm(n)
        for start in range(0, n, 256):
            j = perm[start:start + 256]
            mu, s = model(t["x"][j])
            loss = loss_fn(mu, s, t["r"][j], t["b"][j], tw[j])
            opt.zero_grad()
            loss.backward()
            opt.step()
        model.eval()
        with torch.no_grad():
            mu, s = model(v["x"])
            val = float(loss_fn(mu, s, v["r"], v["b"], vw))
        if val < best - 1e-4:
            best, best_state, patience = val, {k: x.clone() for k, x in
                                               model.state_dict().items()}, 0
        else:
            patience += 1
            if patience >= 20:
                break
    model.load_state_dict(best_state)
    return model.eval()


def metrics(est: np.ndarray, true: np.ndarray) -> dict[str, float]:
    """The paper's figures (cm): MAE, RMSE, R2, MRE (mean |error| / tape DBH, %), bias."""
    e = est - true
    ss_tot = float(np.sum((true - true.mean()) ** 2))
    return {"n": len(e), "mae_cm": float(np.mean(np.abs(e))),
            "rmse_cm": float(np.sqrt(np.mean(e**2))),
            "r2": float(1 - np.sum(e**2) / ss_tot) if ss_tot > 0 else float("nan"),
            "mre_pct": float(100 * np.mean(np.abs(e) / true)), "bias_cm": float(np.mean(e))}


def export(model: Ensemble, x_train: np.ndarray, path: Path, info: dict) -> None:
    import onnx

    path.parent.mkdir(parents=True, exist_ok=True)
    dummy = torch.tensor(x_train[:4])
    program = torch.onnx.export(
        model, (dummy,), input_names=["x"], output_names=["residual_cm", "sigma_cm"],
        dynamic_shapes=({0: torch.export.Dim("n")},), dynamo=True, verbose=False,
    )
    m = program.model_proto
    meta = {
        "inputs": json.dumps(list(INPUTS)),
        "input_min": json.dumps([float(v) for v in x_train.min(0)]),
        "input_max": json.dumps([float(v) for v in x_train.max(0)]),
        "target": "tape DBH - uncorrected DBH (cm); sigma_cm: added to the observation budget",
        "training": json.dumps(info),
    }
    del m.metadata_props[:]
    for k, v in meta.items():
        m.metadata_props.add(key=k, value=v)
    onnx.checker.check_model(m)
    onnx.save(m, str(path))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", type=Path, help="folder of dataset.py CSVs")
    ap.add_argument("--test", nargs="*", default=[], help="run names held out for the table")
    ap.add_argument("--out", type=Path, default=Path(__file__).with_name("residual.onnx"))
    ap.add_argument("--report", type=Path, default=None)
    ap.add_argument("--members", type=int, default=5)
    ap.add_argument("--epochs", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)
    rng = np.random.default_rng(args.seed)
    d = load(args.data)
    test = np.isin(d["run"], args.test)
    train_idx = np.flatnonzero(~test)
    members = [train_member(d, train_idx, rng, args.epochs) for _ in range(args.members)]
    model = Ensemble(members).eval()
    with torch.no_grad():
        mu, s = (t.numpy().astype(float) for t in model(torch.tensor(d["x"])))
    corrected = d["dbh"] + mu
    total = np.hypot(d["b"], s)
    report: dict = {"inputs": list(INPUTS), "train_runs": sorted(set(d["run"][~test])),
                    "test_runs": sorted(set(d["run"][test])),
                    "n_train_trees": len(np.unique(d["tree"][~test])),
                    "n_test_trees": len(np.unique(d["tree"][test])), "splits": {}}
    for name, m in (("train", ~test), ("test", test)):
        if not m.any():
            continue
        z = (d["true"][m] - corrected[m]) / total[m]
        z0 = (d["true"][m] - d["dbh"][m]) / d["b"][m]
        report["splits"][name] = {
            "circle": metrics(d["circle"][m], d["true"][m]),
            "uncorrected": metrics(d["dbh"][m], d["true"][m]),
            "corrected": metrics(corrected[m], d["true"][m]),
            "coverage95_uncorrected": float(np.mean(np.abs(z0) <= 1.96)),
            "coverage95_corrected": float(np.mean(np.abs(z) <= 1.96)),
            "mean_sigma_correction_cm": float(np.mean(s[m])),
        }
    z_off = np.abs(d["true"] - d["dbh"]) <= 1.96 * d["b"]
    z_on = np.abs(d["true"] - corrected) <= 1.96 * total
    report["test_by_run"] = {  # each figure as [uncorrected, corrected]
        run: {"n": int(m.sum()),
              "mae_cm": [float(np.mean(np.abs(v[m] - d["true"][m])))
                         for v in (d["dbh"], corrected)],
              "bias_cm": [float(np.mean(v[m] - d["true"][m])) for v in (d["dbh"], corrected)],
              "coverage95": [float(np.mean(z_off[m])), float(np.mean(z_on[m]))],
              "mean_sigma_correction_cm": float(np.mean(s[m]))}
        for run in report["test_runs"] for m in [d["run"] == run]
    }
    export(model, d["x"][train_idx], args.out,
           {k: report[k] for k in ("train_runs", "n_train_trees")})
    text = json.dumps(report, indent=1)
    if args.report:
        args.report.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
