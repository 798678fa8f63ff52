"""An operator's per-annotator weight: 0 keeps the labels but never trains on them."""

import numpy as np
import torch

from fewhug.config import NetworkConfig, SelectorConfig
from fewhug.selector.model import GoalSelector, bradley_terry_loss
from fewhug.types import Comparison


def test_weighted_loss_is_the_weighted_mean_and_zero_weight_drops_a_comparison():
    f_left, f_right = torch.tensor([0.0, 0.0]), torch.tensor([2.0, -2.0])
    target = torch.tensor([1.0, 1.0])
    per_item = torch.nn.functional.binary_cross_entropy_with_logits(f_right - f_left, target, reduction="none")
    assert torch.isclose(bradley_terry_loss(f_left, f_right, target), per_item.mean())
    w = torch.tensor([1.0, 0.0])
    assert torch.isclose(bradley_terry_loss(f_left, f_right, target, w), per_item[0])


def test_an_excluded_labeller_cannot_move_the_selector():
    cfg = SelectorConfig(net=NetworkConfig(hidden_sizes=(32,)), steps_per_round=150, batch_size=16)
    sel = GoalSelector(2, cfg, torch.device("cpu"), seed=0)
    rng = np.random.default_rng(0)
    goal = np.zeros(2, np.float32)
    for _ in range(64):  # the honest labeller: the state nearer the origin is closer
        a, b = rng.uniform(-1, 1, (2, 2)).astype(np.float32)
        honest = "left" if np.linalg.norm(a) < np.linalg.norm(b) else "right"
        sel.labels.add(Comparison(a, b, goal, honest, "honest"))
        sel.labels.add(Comparison(a, b, goal, "right" if honest == "left" else "left", "liar"))
    sel.labels.labeller_weights["liar"] = 0.0
    assert {c.labeller_id for c in sel.labels.trainable()} == {"honest"} and len(sel.labels) == 128
    sel.train_round()
    near, far = np.array([[0.1, 0.0]], np.float32), np.array([[0.9, 0.0]], np.float32)
    assert sel.distance(near, goal)[0] < sel.distance(far, goal)[0]
