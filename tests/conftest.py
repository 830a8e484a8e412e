import numpy as np
import pytest
import torch

from nfe_engine.engine import Engine
from nfe_engine.model.config import preset
from nfe_engine.model.generator import TriPlaneGenerator


@pytest.fixture(scope="session")
def tiny_engine() -> Engine:
    return Engine.load("init:tiny")


@pytest.fixture()
def tiny_generator() -> TriPlaneGenerator:
    torch.manual_seed(0)
    return TriPlaneGenerator(preset("tiny")).eval()


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(1234)
    np.random.seed(1234)
