"""Simulator constants and the car, driver and sensor parameters (sources in docs/simulator.md)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from phvehicle.datasets.schema import SAMPLE_RATE_HZ

G = 9.81  # gravitational acceleration [m/s^2]
INTERNAL_RATE_HZ = 100.0
DECIMATION = int(round(INTERNAL_RATE_HZ / SAMPLE_RATE_HZ))
BENCHMARK_KM, BENCHMARK_MIN = 55.7, 50.0
GRID_M = 1.0  # spatial grid of the route description
MAX_DESIRED_MPS = 118.0 / 3.6  # the driver never wants more than 118 km/h

# Gear numbers reported while the driveline is decoupled.
NEUTRAL = 0
# Driver modes of the integration loop.
_DRIVE, _HALT, _STAND, _ENGAGE = 0, 1, 2, 3

@dataclass(frozen=True)
class Car:
    """Vehicle, engine, driveline and brake parameters (see docs/simulator.md for the sources)."""

    mass_kg: float
    tyre_radius_m: float
    gear_ratios: tuple[float, ...]  # overall ratios (gearbox x final drive), gears 1..6
    wheel_inertia_kgm2: float  # four wheels + hubs + discs + half-shafts, about the wheel axis
    engine_inertia_kgm2: float  # crankshaft + flywheel + clutch + gearbox input
    driveline_efficiency: float
    road_load_A_N: float
    road_load_C_N_per_mps2: float
    rolling_coefficient: float
    air_density_kgpm3: float
    cda_m2: float
    engine_lag_s: float
    brake_lag_s: float
    brake_gain_N_per_bar: float
    idle_rpm: float
    launch_rpm: float
    torque_curve_rpm: tuple[float, ...]
    torque_curve_Nm: tuple[float, ...]
    drag_torque_Nm: tuple[float, float]  # T_drag(rpm) = -(d0 + d1 rpm)
    # --- modest nonlinear effects that the linear per-gear FIR backbone cannot represent -------------
    # Gearbox drag at the gearbox input shaft, NOT in `trq`: T = a + b n + c n^2 [N m], n = input rpm.
    gearbox_drag_Nm: tuple[float, float, float]
    # ECU drivability filter: the delivered torque follows the request with bounded rates [N m/s].
    torque_rate_limits_Nm_per_s: tuple[float, float]  # (rise, fall)
    # Turbo: torque above the zero-boost level needs boost, which builds with an rpm-dependent lag.
    na_torque_Nm: float  # torque available without boost
    boost_lag_s: float  # boost build-up time constant at boost_lag_ref_rpm
    boost_lag_ref_rpm: float
    boost_lag_exponent: float  # tau(n) = boost_lag_s (ref / n)^exponent, clipped to boost_lag_range_s
    boost_lag_range_s: tuple[float, float]
    boost_release_s: float  # boost decay time constant (lift-off, shifts)
    # Brake pad friction falls with sliding speed: mu(v)/mu_ref = (1 + k v_ref) / (1 + k v).
    brake_mu_speed_coeff: float  # k [1/(m/s)]
    brake_mu_ref_speed_mps: float  # speed at which brake_gain_N_per_bar applies

    def effective_mass(self) -> list[float]:
        """M_eff per gear, index 0 = neutral (engine decoupled), 1..6."""
        r2 = self.tyre_radius_m**2
        base = self.mass_kg + self.wheel_inertia_kgm2 / r2
        return [base] + [base + self.engine_inertia_kgm2 * i * i / r2 for i in self.gear_ratios]


@dataclass(frozen=True)
class Driver:
    """Human driver parameters."""

    reaction_delay_s: float = 0.4
    neuromuscular_lag_s: float = 0.3
    preview_s: float = 1.2
    tracking_time_s: float = 2.0
    max_accel_mps2: float = 1.8  # at standstill, decreasing with speed
    accel_speed_slope: float = 0.035  # max accel = max(0.6, max_accel - slope * v)
    max_decel_mps2: float = 3.0
    anticipation_decel_mps2: float = 0.75  # deceleration the speed plan uses ahead of limits/curves
    anticipation_accel_mps2: float = 0.9
    lateral_accel_mps2: float = 2.4  # comfortable lateral acceleration in curves
    road_load_belief: float = 0.8  # fraction of the true road load the driver feeds forward
    grade_belief: float = 0.7  # fraction of the grade force the driver feeds forward
    brake_deadband_N: float = 250.0  # small deceleration wishes are left to coasting
    declutch_speed_mps: float = 5.5
    upshift_rpm: float = 2000.0  # + upshift_rpm_pedal x pedal fraction
    upshift_rpm_pedal: float = 900.0
    downshift_rpm: float = 1150.0
    min_rpm_after_upshift: float = 1250.0
    min_shift_interval_s: float = 1.5
    engage_time_s: float = 0.6  # select 1st gear before a launch
    clutch_time_s: float = 0.8  # clutch engagement ramp at launch
    halt_decel_mps2: float = 1.5


@dataclass(frozen=True)
class Sensors:
    """Sensor model parameters (applied at 20 Hz)."""

    accel_bias_mps2: float
    accel_noise_std_mps2: float = 0.067
    speed_noise_std_mps: float = 0.03
    alt_noise_std_m: float = 0.3
    alt_drift_std_m: float = 1.5
    alt_drift_time_constant_s: float = 300.0
    alt_drift_smoothing_s: float = 60.0
    torque_quantum_Nm: float = 0.5
    brake_quantum_bar: float = 0.1
    filter_sigma_s: float = 0.04



def make_car(rng: np.random.Generator) -> Car:
    """The benchmark-like car; road load is drawn within the documented ranges."""
    mass = 1500.0
    f_r = float(rng.uniform(0.0075, 0.0090))
    rho = float(rng.uniform(1.17, 1.23))
    cda = 0.70
    spin_loss = 10.0  # constant wheel-side drag (bearings, pads, final drive) [N], part of A
    return Car(
        mass_kg=mass, tyre_radius_m=0.316, gear_ratios=(12.8, 7.9, 5.3, 3.9, 3.1, 2.4),
        wheel_inertia_kgm2=3.8, engine_inertia_kgm2=0.14, driveline_efficiency=0.95,
        road_load_A_N=mass * G * f_r + spin_loss, road_load_C_N_per_mps2=0.5 * rho * cda,
        rolling_coefficient=f_r, air_density_kgpm3=rho, cda_m2=cda,
        engine_lag_s=0.15, brake_lag_s=0.12, brake_gain_N_per_bar=160.0,
        idle_rpm=850.0, launch_rpm=1200.0,
        torque_curve_rpm=(0.0, 800.0, 1000.0, 1250.0, 1500.0, 1750.0, 2500.0, 3000.0, 3500.0, 4000.0,
                          4500.0, 5000.0),
        torque_curve_Nm=(140.0, 140.0, 170.0, 230.0, 290.0, 300.0, 300.0, 285.0, 255.0, 215.0,
                         160.0, 80.0),
        drag_torque_Nm=(10.0, 0.008),
        gearbox_drag_Nm=(0.0, 0.05e-3, 0.05e-6),
        torque_rate_limits_Nm_per_s=(300.0, 500.0),
        na_torque_Nm=80.0, boost_lag_s=0.7, boost_lag_ref_rpm=1500.0, boost_lag_exponent=2.0,
        boost_lag_range_s=(0.15, 2.0), boost_release_s=0.3,
        brake_mu_speed_coeff=0.002, brake_mu_ref_speed_mps=15.0,
    )


def make_sensors(rng: np.random.Generator) -> Sensors:
    """Sensor parameters; the accelerometer bias is a seeded draw near 0.02 m/s^2."""
    return Sensors(accel_bias_mps2=float(np.clip(rng.normal(0.02, 0.002), 0.015, 0.025)))

