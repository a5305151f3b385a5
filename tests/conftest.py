"""Shared fixtures."""

from __future__ import annotations

import pytest
import torch

# The suite runs many small tensor ops on a 2-core machine; intra-op threads
# only add hand-offs there (and collapse under load).
torch.set_num_threads(1)


@pytest.fixture(
    params=[
        "cpu",
        pytest.param(
            "cuda",
            marks=[
                pytest.mark.gpu,
                pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA"),
            ],
        ),
    ]
)
def device(request) -> str:
    """Every device test runs on CPU, and on CUDA where a GPU is present."""
    return request.param
