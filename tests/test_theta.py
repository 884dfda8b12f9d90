import numpy as np
import pytest

from advgym.data.theta import THETA_NAMES, final_theta, theta_column, theta_index, theta_vector


def test_theta_is_built_and_read_by_name_in_any_column_order():
    assert theta_vector(0.25, 0.1).tolist() == [0.25, 0.1]
    flipped = theta_vector(progress=0.25, noise=0.1, names=("noise", "progress"))
    assert flipped.tolist() == [0.1, 0.25]
    rows = np.stack([theta_vector(0.5, 0.0), theta_vector(1.0, 0.3)])
    assert theta_column(rows, THETA_NAMES, "noise").tolist() == [0.0, 0.3]
    assert float(theta_column(flipped, ("noise", "progress"), "progress")) == 0.25
    assert final_theta(("noise", "progress")).tolist() == [0.0, 1.0]


def test_unknown_components_and_wrong_widths_are_refused():
    with pytest.raises(ValueError, match="no 'temperature' component"):
        theta_index(THETA_NAMES, "temperature")
    with pytest.raises(ValueError, match=r"expected \(\.\.\., 2\)"):
        theta_column(np.zeros((4, 3)), THETA_NAMES, "noise")
    with pytest.raises(ValueError, match="not progress or noise"):
        theta_vector(0.5, names=("progress", "temperature"))
    with pytest.raises(ValueError, match=r"give the AVF.s theta_default"):
        final_theta(("temperature",))


def test_a_theta_without_a_final_value_says_what_advgym_knows_and_what_to_do() -> None:
    from advgym.data.theta import final_theta

    with pytest.raises(ValueError, match=r"\['skill'\] have no final-agent value \(advgym knows progress, noise\)"):
        final_theta(["progress", "skill"])
