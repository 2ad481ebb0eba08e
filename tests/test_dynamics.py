import numpy as np
import pytest
from scipy.integrate import solve_ivp

from sr_mav.vehicle.airframe import load_airframe
from sr_mav.vehicle.dynamics import derivatives, rk4_integrate
from sr_mav.vehicle.frames import ned_to_paper, paper_to_ned
from sr_mav.vehicle.plant import QuadrotorPlant
from sr_mav.vehicle.state import hover_input, linearize_hover


@pytest.fixture(params=["jmavsim", "iris"])
def airframe(request):
    return load_airframe(request.param)


def test_hover_is_an_equilibrium(airframe):
    params = airframe.params_vector()
    x = np.zeros(12)
    x[:3] = [3.0, -2.0, -5.0]
    assert np.abs(derivatives(x, hover_input(params), params)).max() < 1e-12
    # and the plant stays put for a second with the hover wrench through the mixer
    plant = QuadrotorPlant(airframe, 0.001, x)
    plant.advance(hover_input(params), 1000)
    assert np.abs(plant.state - x).max() < 1e-9


def test_hover_thrust_splits_evenly_for_a_symmetric_quad():
    a = load_airframe("jmavsim")
    assert np.allclose(a.hover_rotor_thrusts(), a.hover_thrust_n / 4)


@pytest.mark.parametrize("yaw", [0.0, 0.7])
def test_linearization_matches_finite_differences(airframe, yaw):
    params = airframe.params_vector()
    a, b = linearize_hover(params, yaw)
    x0 = np.zeros(12)
    x0[8] = yaw
    u0 = hover_input(params)
    h = 1e-6
    a_fd = np.column_stack([(derivatives(x0 + h * e, u0, params) - derivatives(x0 - h * e, u0, params)) / (2 * h)
                            for e in np.eye(12)])
    b_fd = np.column_stack([(derivatives(x0, u0 + h * e, params) - derivatives(x0, u0 - h * e, params)) / (2 * h)
                            for e in np.eye(4)])
    assert np.abs(a - a_fd).max() < 1e-7
    assert np.abs(b - b_fd).max() < 1e-7


def test_linearization_has_the_authors_structure():
    params = load_airframe("jmavsim").params_vector()
    params[5] = 0.0  # the authors' model has no drag
    a, b = linearize_hover(params)
    g, m = params[1], params[0]
    assert a[3, 7] == pytest.approx(-g)  # x_ddot = -g theta
    assert a[4, 6] == pytest.approx(g)  # y_ddot = g phi
    assert b[5, 0] == pytest.approx(-1 / m)  # z_ddot = -dF/m (z down)


def test_rk4_at_1ms_matches_a_tight_reference_integration():
    airframe = load_airframe("jmavsim")
    params = airframe.params_vector()
    x0 = np.array([0, 0, -1, 0.5, -0.3, 0.2, 0.2, -0.15, 0.3, 1.0, -0.5, 0.4])
    u = hover_input(params) + np.array([0.5, 0.01, -0.02, 0.005])
    ours = rk4_integrate(x0, u, params, 0.001, 1000)
    ref = solve_ivp(lambda t, x: derivatives(x, u, params), (0, 1.0), x0, rtol=1e-12, atol=1e-12, method="DOP853")
    assert np.abs(ours - ref.y[:, -1]).max() < 1e-9


def test_rotor_saturation_limits_the_wrench():
    airframe = load_airframe("jmavsim")
    plant = QuadrotorPlant(airframe, 0.001)
    u = plant.saturate(np.array([100.0, 0, 0, 0]))
    assert u[0] == pytest.approx(4 * airframe.rotor_max_thrust_n)
    u = plant.saturate(np.array([7.848, 0, 0, 5.0]))
    thrusts = np.linalg.solve(airframe.mixer(), u)
    assert thrusts.min() >= -1e-12 and thrusts.max() <= airframe.rotor_max_thrust_n + 1e-12
    assert abs(u[3]) <= airframe.wrench_limits()[1][3] + 1e-12


def test_frames_flip_only_the_vertical_axis():
    p = np.array([1.0, 2.0, 3.0])
    assert np.allclose(paper_to_ned(p), [1.0, 2.0, -3.0])
    assert np.allclose(ned_to_paper(paper_to_ned(p)), p)
