"""Regression test for the gtsam 4.3.0 wheel trap (../shared/repro/gtsam_imu_chain.py, kept here so a
user's clone has it): iSAM2 over a well-posed IMU chain must never report an indeterminant system."""

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import B, V, X


def run_chain(with_pose_priors: bool, with_odometry: bool, keyframes: int = 150) -> str:
    params = gtsam.PreintegrationParams.MakeSharedU(9.81)
    params.setAccelerometerCovariance(np.eye(3) * 0.01**2)
    params.setGyroscopeCovariance(np.eye(3) * 0.001**2)
    params.setIntegrationCovariance(np.eye(3) * 1e-8)
    isam = gtsam.ISAM2()
    bias = gtsam.imuBias.ConstantBias()
    velocity = np.array([2.0, 0.0, 0.0])

    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 0.1)))
    graph.add(gtsam.PriorFactorVector(V(0), velocity, gtsam.noiseModel.Isotropic.Sigma(3, 0.1)))
    graph.add(gtsam.PriorFactorConstantBias(B(0), bias, gtsam.noiseModel.Isotropic.Sigma(6, 0.01)))
    values.insert(X(0), gtsam.Pose3())
    values.insert(V(0), velocity)
    values.insert(B(0), bias)
    isam.update(graph, values)

    bias_walk = gtsam.noiseModel.Diagonal.Sigmas(np.sqrt(0.1) * np.r_[[1e-3] * 3, [1e-4] * 3])
    odometry_noise = gtsam.noiseModel.Diagonal.Sigmas(np.r_[[0.01] * 3, [0.05] * 3])
    prior_noise = gtsam.noiseModel.Diagonal.Sigmas(np.r_[[10.0] * 3, [1.0, 3.0, 5.0]])
    for k in range(1, keyframes):
        pim = gtsam.PreintegratedImuMeasurements(params, bias)
        for _ in range(20):  # 0.1 s at 200 Hz: level, unaccelerated
            pim.integrateMeasurement(np.array([0.0, 0.0, 9.81]), np.zeros(3), 0.005)
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        graph.add(gtsam.ImuFactor(X(k - 1), V(k - 1), X(k), V(k), B(k - 1), pim))
        graph.add(gtsam.BetweenFactorConstantBias(B(k - 1), B(k), gtsam.imuBias.ConstantBias(), bias_walk))
        if with_odometry:
            step = gtsam.Pose3(gtsam.Rot3(), gtsam.Point3(0.2, 0.0, 0.0))
            graph.add(gtsam.BetweenFactorPose3(X(k - 1), X(k), step, odometry_noise))
        truth = gtsam.Pose3(gtsam.Rot3(), gtsam.Point3(0.2 * k, 0.0, 0.0))
        if with_pose_priors and k % 10 == 0:
            graph.add(gtsam.PriorFactorPose3(X(k), truth, prior_noise))
        values.insert(X(k), truth)
        values.insert(V(k), velocity)
        values.insert(B(k), bias)
        try:
            isam.update(graph, values)
        except RuntimeError:
            return f"fail at {k}"
    return "ok"


@pytest.mark.parametrize("with_pose_priors", [False, True])
@pytest.mark.parametrize("with_odometry", [False, True])
def test_isam2_imu_chain_is_solvable(with_pose_priors, with_odometry):
    assert run_chain(with_pose_priors, with_odometry) == "ok"


def test_final_estimate_matches_constant_velocity_truth():
    """Not just 'no exception': the chain must also land where the boat went (0.2 m per keyframe)."""
    params = gtsam.PreintegrationParams.MakeSharedU(9.81)
    params.setAccelerometerCovariance(np.eye(3) * 0.01**2)
    params.setGyroscopeCovariance(np.eye(3) * 0.001**2)
    params.setIntegrationCovariance(np.eye(3) * 1e-8)
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 0.01)))
    graph.add(gtsam.PriorFactorVector(V(0), np.array([2.0, 0, 0]), gtsam.noiseModel.Isotropic.Sigma(3, 0.01)))
    graph.add(
        gtsam.PriorFactorConstantBias(B(0), gtsam.imuBias.ConstantBias(), gtsam.noiseModel.Isotropic.Sigma(6, 0.01))
    )
    values.insert(X(0), gtsam.Pose3())
    values.insert(V(0), np.array([2.0, 0, 0]))
    values.insert(B(0), gtsam.imuBias.ConstantBias())
    pim = gtsam.PreintegratedImuMeasurements(params, gtsam.imuBias.ConstantBias())
    for _ in range(200):
        pim.integrateMeasurement(np.array([0.0, 0.0, 9.81]), np.zeros(3), 0.005)
    graph.add(gtsam.ImuFactor(X(0), V(0), X(1), V(1), B(0), pim))
    values.insert(X(1), gtsam.Pose3(gtsam.Rot3(), gtsam.Point3(1.0, 0.5, 0.0)))
    values.insert(V(1), np.zeros(3))
    result = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
    np.testing.assert_allclose(result.atPose3(X(1)).translation(), [2.0, 0.0, 0.0], atol=1e-3)
