//! The energy account and the paper's efficiency metric E (eq. 14).
//!
//! `E(t) = 1 − ∫Q_overflow dt / ∫ω_engine·L_pump dt`, with `Q_overflow` the main relief's flow
//! from the pump node's flow balance, `ω_engine` in rev/s and `L_pump` the pump's maximum
//! nominal displacement. Alongside it, every hydraulic and mechanical power is integrated
//! so the books can be checked: the pump's hydraulic energy must equal the losses plus the
//! work done on the actuators plus what is stored in compressed oil, and that work must equal
//! the change of kinetic and potential energy plus friction, cushion and brake losses.

/// Flows and powers of one step, as the integrator computed them (internal).
pub(crate) struct StepFlows<'a> {
    pub(crate) ps: f64,
    pub(crate) pr: &'a [[f64; 2]; 3],
    pub(crate) q_pump: f64,
    pub(crate) q_relief: f64,
    pub(crate) q_unloading: f64,
    pub(crate) nominal_flow: f64,
    pub(crate) pump_shaft_power: f64,
    pub(crate) evals_q_p: [[f64; 2]; 3],
    pub(crate) evals_q_t: [[f64; 2]; 3],
    pub(crate) evals_q_m: [[f64; 2]; 3],
    pub(crate) evals_q_r: [[f64; 2]; 3],
    pub(crate) evals_q_l: [f64; 3],
    /// Actuator 0's reliefs discharge into its other port (swing crossover), not to tank.
    pub(crate) swing_relief_internal: bool,
    /// Chamber capacitances divided by dt.
    pub(crate) cap: &'a [[f64; 2]; 3],
    pub(crate) p_old: &'a [[f64; 2]; 3],
    pub(crate) a: &'a [[f64; 2]; 3],
    pub(crate) v_old: &'a [f64; 3],
    pub(crate) v_new: &'a [f64; 3],
    pub(crate) tau_hyd: &'a [f64; 3],
    pub(crate) tau_fric: &'a [f64; 3],
    pub(crate) tau_stop: &'a [f64; 3],
    pub(crate) tau_brake: f64,
}

/// Integrated energies (J) and volumes (m³) since the last reset.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct EnergyAccount {
    /// Simulated time covered (s).
    pub time_s: f64,
    /// Pump shaft energy from the engine (J).
    pub pump_shaft_j: f64,
    /// Pump hydraulic output `∫p_s·Q_pump` (J).
    pub pump_hydraulic_j: f64,
    /// Main relief loss `∫p_s·Q_relief` (J).
    pub relief_j: f64,
    /// Unloading (centre-bypass) loss (J).
    pub unloading_j: f64,
    /// Meter-in throttling `∫(p_s − p_j)·Q_P→j` (J).
    pub meter_in_j: f64,
    /// Meter-out energy leaving the chambers to tank `∫p_j·Q_j→T` (J).
    pub meter_out_j: f64,
    /// Energy brought into chambers by anti-cavitation make-up `∫p_j·Q_makeup` (J).
    pub makeup_j: f64,
    /// Port and swing crossover relief losses (J).
    pub line_relief_j: f64,
    /// `line_relief_j` by actuator (swing, boom, arm), to tell which joint drives into a relief.
    pub line_relief_by_joint_j: [f64; 3],
    /// The swing's share of `line_relief_j` while the house decelerates: its kinetic energy
    /// (and any pump flow of a reversed valve) braked on the crossover reliefs.
    pub swing_relief_braking_j: f64,
    /// Internal leakage losses (J).
    pub leakage_j: f64,
    /// Work done compressing oil `∫p·C·ṗ` (J; returned when it decompresses).
    pub compression_j: f64,
    /// Hydraulic work on the actuators from the chamber flow balance `∫Σp·a·θ̇` (J).
    pub actuator_hydraulic_j: f64,
    /// Mechanical work of the hydraulic torques on the joints `∫Σ τ_hyd·θ̇` (J).
    pub actuator_mechanical_j: f64,
    /// Seal and swing friction loss (J).
    pub friction_j: f64,
    /// Work absorbed by cushions and end-stop contacts (J).
    pub end_stop_j: f64,
    /// Swing brake loss while slipping (J).
    pub brake_j: f64,
    /// `∫Q_overflow dt` (m³).
    pub relief_volume_m3: f64,
    /// `∫ω_engine·L_pump dt` (m³).
    pub nominal_volume_m3: f64,
}

impl EnergyAccount {
    /// The paper's E: 1 with no overflow, 0 when everything the pump could deliver overflows.
    #[must_use]
    pub fn efficiency(&self) -> f64 {
        if self.nominal_volume_m3 > 0.0 {
            1.0 - self.relief_volume_m3 / self.nominal_volume_m3
        } else {
            1.0
        }
    }

    /// Pump hydraulic energy not accounted for by losses, storage and actuator work (J).
    #[must_use]
    pub fn hydraulic_imbalance_j(&self) -> f64 {
        self.pump_hydraulic_j
            - (self.relief_j + self.unloading_j + self.meter_in_j + self.meter_out_j
                - self.makeup_j
                + self.line_relief_j
                + self.leakage_j
                + self.compression_j
                + self.actuator_hydraulic_j)
    }

    pub(crate) fn add_step(&mut self, dt: f64, s: &StepFlows<'_>) {
        self.time_s += dt;
        self.pump_shaft_j += s.pump_shaft_power * dt;
        self.pump_hydraulic_j += s.ps * s.q_pump * dt;
        self.relief_j += s.ps * s.q_relief * dt;
        self.unloading_j += s.ps * s.q_unloading * dt;
        self.relief_volume_m3 += s.q_relief * dt;
        self.nominal_volume_m3 += s.nominal_flow * dt;
        for k in 0..3 {
            let [pa, pb] = s.pr[k];
            for (c, &pc) in [pa, pb].iter().enumerate() {
                self.meter_in_j += (s.ps - pc) * s.evals_q_p[k][c] * dt;
                self.meter_out_j += pc * s.evals_q_t[k][c] * dt;
                self.makeup_j += pc * s.evals_q_m[k][c] * dt;
                self.compression_j += pc * s.cap[k][c] * (pc - s.p_old[k][c]) * dt;
            }
            let line_relief = if k == 0 && s.swing_relief_internal {
                ((pa - pb) * s.evals_q_r[k][0] + (pb - pa) * s.evals_q_r[k][1]) * dt
            } else {
                (pa * s.evals_q_r[k][0] + pb * s.evals_q_r[k][1]) * dt
            };
            self.line_relief_j += line_relief;
            self.line_relief_by_joint_j[k] += line_relief;
            if k == 0 && s.v_new[0] * (s.v_new[0] - s.v_old[0]) < 0.0 {
                self.swing_relief_braking_j += line_relief;
            }
            self.leakage_j += (pa - pb) * s.evals_q_l[k] * dt;
            self.actuator_hydraulic_j += (pa * s.a[k][0] - pb * s.a[k][1]) * s.v_old[k] * dt;
            self.actuator_mechanical_j += s.tau_hyd[k] * s.v_new[k] * dt;
            self.friction_j += s.tau_fric[k] * s.v_new[k] * dt;
            self.end_stop_j -= s.tau_stop[k] * s.v_new[k] * dt;
        }
        self.brake_j += s.tau_brake * s.v_new[0] * dt;
    }
}
