"""Plant parameters: Table 1 of the paper in SI units, plus the valve model we chose."""

from __future__ import annotations

import math
from dataclasses import dataclass

from rollservo_core.errors import ParameterError
from rollservo_core.params import spec


@dataclass(frozen=True)
class PlantParams:
    """Hydraulic servo cylinder of the rolling mill (paper Table 1, eq. 1–4).

    The valve is modelled with a normalised command ``u`` in [-1, 1] moving the spool to
    ``x_v = u * spool_max_m`` (Table 1's ``k_sv`` is printed with the units of a flow gain,
    m^3/(V s), while eq. 3 defines it as spool travel per ampere; it is not used).
    """

    viscous_damping_n_s_per_m: float = spec(2.25e6, "N s/m", low=0.0, doc="B_p")
    bulk_modulus_pa: float = spec(7.0e8, "Pa", low=0.0, low_open=True, doc="beta_e")
    supply_pressure_pa: float = spec(3.8e7, "Pa", low=0.0, low_open=True, doc="p_s")
    return_pressure_pa: float = spec(
        0.0, "Pa", low=0.0, high=0.0, doc="p_r (Table 1: 0; the model assumes it)"
    )
    oil_density_kg_per_m3: float = spec(850.0, "kg/m^3", low=0.0, low_open=True, doc="rho")
    piston_area_m2: float = spec(0.1256, "m^2", low=0.0, low_open=True, doc="A_p")
    leakage_m5_per_n_s: float = spec(5e-16, "m^5/(N s)", low=0.0, doc="C_t")
    mass_kg: float = spec(1500.0, "kg", low=0.0, low_open=True, doc="m, piston and load")
    spring_stiffness_n_per_m: float = spec(2.5e9, "N/m", low=0.0, doc="k")
    discharge_coefficient: float = spec(0.61, "1", low=0.0, low_open=True, doc="C_d")
    area_gradient_m: float = spec(0.025, "m", low=0.0, low_open=True, doc="w")
    volume_m3: float = spec(3.768e-3, "m^3", low=0.0, low_open=True, doc="V")
    spool_max_m: float = spec(
        1.0e-3,
        "m",
        low=0.0,
        low_open=True,
        doc="spool travel at |u| = 1 (our valve model, not in Table 1)",
    )
    # realism options, each off by default
    valve_natural_frequency_rad_s: float = spec(
        0.0, "rad/s", low=0.0, doc="second-order servo valve; 0: ideal valve x_v = u x_v,max"
    )
    valve_damping: float = spec(0.7, "1", low=0.0, low_open=True, doc="servo valve damping")
    spool_stroke_limit_m: float = spec(
        math.inf,
        "m",
        low=0.0,
        low_open=True,
        off=math.inf,
        doc="mechanical spool stroke limit |x_v|",
    )
    valve_null_leakage_m5_per_n_s: float = spec(
        0.0, "m^5/(N s)", low=0.0, doc="valve leakage flow per load pressure at null"
    )
    end_stop_min_m: float = spec(
        -math.inf, "m", off=-math.inf, doc="cylinder end stop (retracted)"
    )
    end_stop_max_m: float = spec(math.inf, "m", off=math.inf, doc="cylinder end stop (extended)")

    def validate(self) -> None:
        """Cross-field checks (single-field ranges are checked by the field specs)."""
        if not self.end_stop_min_m < self.end_stop_max_m:
            raise ParameterError("end_stop_min_m", "must be below end_stop_max_m")

    @property
    def has_realism_options(self) -> bool:
        """True when any option beyond eq. 1–4 is on."""
        return (
            self.valve_natural_frequency_rad_s > 0.0
            or math.isfinite(self.spool_stroke_limit_m)
            or self.valve_null_leakage_m5_per_n_s > 0.0
            or math.isfinite(self.end_stop_min_m)
            or math.isfinite(self.end_stop_max_m)
        )

    @property
    def hydraulic_stiffness_n_per_m(self) -> float:
        """4 beta_e A_p^2 / V in N/m."""
        return 4.0 * self.bulk_modulus_pa * self.piston_area_m2**2 / self.volume_m3

    @property
    def flow_gain_m2_per_s(self) -> float:
        """K_q = C_d w sqrt(p_s / rho): load flow per metre of spool at p_l = 0, m^2/s."""
        return (
            self.discharge_coefficient
            * self.area_gradient_m
            * math.sqrt(self.supply_pressure_pa / self.oil_density_kg_per_m3)
        )

    @property
    def input_gain_m_per_s3(self) -> float:
        """b = 4 beta_e A_p K_q x_v,max / (V m): jerk per unit command at p_l = 0, m/s^3."""
        return (
            4.0
            * self.bulk_modulus_pa
            * self.piston_area_m2
            * self.flow_gain_m2_per_s
            * self.spool_max_m
            / (self.volume_m3 * self.mass_kg)
        )

    def third_order_coefficients(self) -> tuple[float, float, float]:
        """a1, a2, a3 of eq. 5 (a3 multiplies x3; the paper prints it alone), SI units."""
        c = 4.0 * self.bulk_modulus_pa / self.volume_m3
        m, k, bp, ct, ap = (
            self.mass_kg,
            self.spring_stiffness_n_per_m,
            self.viscous_damping_n_s_per_m,
            self.leakage_m5_per_n_s,
            self.piston_area_m2,
        )
        a1 = -c * ct * k / m
        a2 = -k / m - c * (ap**2 + ct * bp) / m
        a3 = -bp / m - c * ct
        return a1, a2, a3
