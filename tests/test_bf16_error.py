"""The bf16 closeness check of tests/bf16_error.py on small hand-made trees: what it refuses,
and the one kind of leaf (a key bias, whose gradient is zero analytically) it measures
differently."""

import numpy as np
import pytest

from bf16_error import assert_as_close_as_the_reference


def _grads(key_bias, query_bias=(1.0, -2.0, 0.5), kernel=(0.3, 0.4)):
    return {"attn": {"key": {"bias": np.array(key_bias, np.float32)},
                     "query": {"bias": np.array(query_bias, np.float32)}},
            "mlp": {"kernel": np.array(kernel, np.float32)}}


def test_a_leaf_twice_as_far_off_as_the_reference_plus_slack_is_refused():
    truth = _grads([1e-7, 0.0, -1e-7])
    ref = _grads([1e-7, 0.0, -1e-7], kernel=(0.31, 0.4))  # 2% off
    assert_as_close_as_the_reference(_grads([1e-7, 0.0, -1e-7], kernel=(0.32, 0.4)), ref, truth, "")
    with pytest.raises(AssertionError, match=r"\['mlp'\]\['kernel'\]: relative error"):
        assert_as_close_as_the_reference(_grads([1e-7, 0.0, -1e-7], kernel=(0.35, 0.4)), ref, truth, "")


def test_a_key_bias_is_not_measured_by_its_rounding_noise():
    """The H200's failure of the thirty-fifth session in small: the float32 key-bias gradient is
    noise (1e-7 beside a query bias of norm ~2.3) and the kernel's bf16 one is 50x further from
    it than the reference's; every other leaf is exact. That passes."""
    truth = _grads([1e-7, 0.0, -1e-7])
    ref = _grads([1e-5, -1e-5, 0.0])
    assert_as_close_as_the_reference(_grads([5e-4, 5e-4, -5e-4]), ref, truth, "")


def test_a_key_bias_that_matters_is_refused_not_skipped():
    truth = _grads([0.1, 0.0, -0.1])  # 6% of the query bias's norm: not negligible
    with pytest.raises(AssertionError, match=r"\['key'\]\['bias'\]: float32 norm .* not negligible"):
        assert_as_close_as_the_reference(truth, truth, truth, "")
