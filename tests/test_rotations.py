"""Rotations: the one-quaternion fast path of ``quat_to_matrix`` against the batched path
and against Pinocchio's quaternion-to-matrix."""

import numpy as np
import pinocchio as pin
import pytest

from deepleng_ctrl.rotations import quat_to_matrix


def test_quat_to_matrix_one_and_batched_agree_with_pinocchio():
    rng = np.random.default_rng(7)
    quats = rng.standard_normal((20, 4))
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    batched = quat_to_matrix(quats)
    assert batched.shape == (20, 3, 3)
    for q, r_batch in zip(quats, batched):
        r_one = quat_to_matrix(q)
        assert r_one.shape == (3, 3)
        np.testing.assert_allclose(r_one, r_batch, rtol=0.0, atol=1e-15)
        # pinocchio's Quaternion takes (w, x, y, z); the package's layout is (x, y, z, w)
        r_pin = pin.Quaternion(q[3], q[0], q[1], q[2]).toRotationMatrix()
        np.testing.assert_allclose(r_one, r_pin, rtol=0.0, atol=1e-14)
        np.testing.assert_allclose(r_one @ r_one.T, np.eye(3), rtol=0.0, atol=1e-14)
    # a list (not an array) and a (1, 4) batch take the general path with the same result
    np.testing.assert_allclose(quat_to_matrix(list(quats[0])), batched[0], rtol=0.0, atol=1e-15)
    assert quat_to_matrix(quats[:1]).shape == (1, 3, 3)


def test_bad_rotation_inputs_are_named():
    from deepleng_ctrl.rotations import quat_from_axis_angle

    with pytest.raises(ValueError, match=r"shape \(\.\.\., 4\)"):
        quat_to_matrix(np.zeros(3))
    with pytest.raises(ValueError, match="rotation angle must be a finite number"):
        quat_from_axis_angle([0.0, 0.0, 1.0], float("nan"))
    with pytest.raises(ValueError, match="finite non-zero 3-vector"):
        quat_from_axis_angle([0.0, 1.0], 0.3)
