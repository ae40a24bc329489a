"""Fixtures shared by the prediction tests: a small EconomicGrasp and a predictor that keeps every grasp."""

import pytest
import torch

from modfl.grasp.inference import GraspPredictor, PredictOptions


@pytest.fixture(scope="module")
def model():
    from modfl.models.economicgrasp import build_model

    torch.manual_seed(0)
    return build_model("tiny", num_points=1024, num_seeds=64).eval()


@pytest.fixture(scope="module")
def predictor(model):
    return GraspPredictor(model, options=PredictOptions(collision_thresh=0, top_k=0))
