//! The `[plant]` table of the machine TOML: every physical parameter of the simulated
//! excavator, its integration settings and its virtual ECUs.
//!
//! Each table is `deny_unknown_fields` and is validated right after parsing by
//! [`PlantConfig::validate`]. Ranges are written as positive containment, so NaN fails, and
//! errors name the full field path and the value. The values and their sources live in
//! `configs/excavator-22t.toml`; the struct docs give units and meaning only.

use serde::Deserialize;

use crate::error::Error;

/// Checks `lo <= v <= hi` (NaN fails) and names the field on failure.
fn range(prefix: &str, name: &str, v: f64, lo: f64, hi: f64) -> Result<(), Error> {
    if (lo..=hi).contains(&v) {
        Ok(())
    } else {
        Err(Error::range(&format!("{prefix}.{name}"), v, lo, hi))
    }
}

/// The whole `[plant]` table.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PlantConfig {
    /// Integration step, seed, gravity, solver limits.
    pub sim: SimConfig,
    /// Hydraulic fluid and orifice law.
    pub oil: OilConfig,
    /// Masses and inertias of the moving bodies.
    pub bodies: BodiesConfig,
    /// The boom cylinders (lumped: `count` identical cylinders in parallel).
    pub boom_cylinder: CylinderConfig,
    /// The arm (stick) cylinder.
    pub arm_cylinder: CylinderConfig,
    /// Swing motor, reduction, brake and crossover reliefs.
    pub swing_drive: SwingDriveConfig,
    /// The three directional valve sections.
    pub valves: ValvesConfig,
    /// Variable-displacement pump under positive-flow control.
    pub pump: PumpConfig,
    /// Main relief valve at the pump outlet.
    pub relief: ReliefConfig,
    /// Unloading (centre-bypass) path of the pump line at neutral.
    pub unloading: UnloadingConfig,
    /// Diesel engine and its governor.
    pub engine: EngineConfig,
    /// Sensor models (mount offsets, noise, filtering).
    pub sensors: SensorsConfig,
    /// Virtual ECU periods and timeouts.
    pub ecus: EcusConfig,
    /// Initial state.
    pub initial: InitialConfig,
}

impl PlantConfig {
    /// Validates every table; the first violated rule is returned.
    ///
    /// # Errors
    /// [`Error::Config`] naming the field path (`plant.…`), the value and the rule.
    pub fn validate(&self) -> Result<(), Error> {
        self.sim.validate("plant.sim")?;
        self.oil.validate("plant.oil")?;
        self.bodies.validate("plant.bodies")?;
        self.boom_cylinder.validate("plant.boom_cylinder")?;
        self.arm_cylinder.validate("plant.arm_cylinder")?;
        self.swing_drive.validate("plant.swing_drive")?;
        self.valves.swing.validate("plant.valves.swing")?;
        self.valves.boom.validate("plant.valves.boom")?;
        self.valves.arm.validate("plant.valves.arm")?;
        self.pump.validate("plant.pump")?;
        self.relief.validate("plant.relief")?;
        self.unloading.validate("plant.unloading")?;
        self.engine.validate("plant.engine")?;
        self.sensors.validate("plant.sensors")?;
        self.ecus.validate("plant.ecus")?;
        self.initial.validate("plant.initial", self)?;
        if self.relief.set_pressure_pa >= self.boom_cylinder.port_relief_pa
            || self.relief.set_pressure_pa >= self.arm_cylinder.port_relief_pa
        {
            return Err(Error::rule(
                "plant.relief.set_pressure_pa",
                self.relief.set_pressure_pa,
                "must be below the cylinders' port_relief_pa (port reliefs protect against \
                 external loads, the main relief against the pump)",
            ));
        }
        Ok(())
    }
}

/// `[plant.sim]`: integration settings.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SimConfig {
    /// Fixed physics step (s).
    pub dt_s: f64,
    /// Seed of every noise source; the same seed and inputs give the same bits.
    pub seed: u64,
    /// Gravitational acceleration (m/s²).
    pub gravity_m_s2: f64,
    /// Newton iterations per step for the pressures and the pump node, at most.
    pub newton_max_iterations: u32,
    /// Newton stops when every flow-balance residual (each chamber and the pump node) is
    /// below this (m³/s): the oil a step may create or lose per second.
    pub newton_tolerance_m3_s: f64,
}

impl SimConfig {
    fn validate(&self, p: &str) -> Result<(), Error> {
        range(p, "dt_s", self.dt_s, 1e-5, 2e-3)?;
        range(p, "gravity_m_s2", self.gravity_m_s2, 9.7, 9.9)?;
        range(
            p,
            "newton_max_iterations",
            f64::from(self.newton_max_iterations),
            1.0,
            50.0,
        )?;
        range(
            p,
            "newton_tolerance_m3_s",
            self.newton_tolerance_m3_s,
            1e-13,
            1e-6,
        )
    }
}

/// `[plant.oil]`: fluid properties and the orifice law.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct OilConfig {
    /// Density (kg/m³).
    pub density_kg_m3: f64,
    /// Bulk modulus of the oil itself (Pa).
    pub oil_bulk_modulus_pa: f64,
    /// Effective bulk modulus of hose walls (Pa).
    pub hose_bulk_modulus_pa: f64,
    /// Effective bulk modulus of steel cylinder walls (Pa).
    pub wall_bulk_modulus_pa: f64,
    /// Orifice discharge coefficient.
    pub discharge_coefficient: f64,
    /// Pressure drop below which orifice flow turns laminar (Pa).
    pub laminar_transition_pa: f64,
    /// Return-line (tank) pressure, gauge (Pa).
    pub tank_pressure_pa: f64,
}

impl OilConfig {
    fn validate(&self, p: &str) -> Result<(), Error> {
        range(p, "density_kg_m3", self.density_kg_m3, 700.0, 1000.0)?;
        range(
            p,
            "oil_bulk_modulus_pa",
            self.oil_bulk_modulus_pa,
            5e8,
            2.5e9,
        )?;
        range(
            p,
            "hose_bulk_modulus_pa",
            self.hose_bulk_modulus_pa,
            1e7,
            2e9,
        )?;
        range(
            p,
            "wall_bulk_modulus_pa",
            self.wall_bulk_modulus_pa,
            1e9,
            2e11,
        )?;
        range(
            p,
            "discharge_coefficient",
            self.discharge_coefficient,
            0.5,
            0.9,
        )?;
        range(
            p,
            "laminar_transition_pa",
            self.laminar_transition_pa,
            1e3,
            1e6,
        )?;
        range(p, "tank_pressure_pa", self.tank_pressure_pa, 0.0, 1e6)
    }
}

/// `[plant.bodies]`: rigid bodies. Centres of mass are given in each link's chord frame
/// (along the chord from its proximal pin, and normal to it, positive to the upper side).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct BodiesConfig {
    /// Boom mass including its cylinders (kg).
    pub boom_mass_kg: f64,
    /// Boom COM along the chord from the foot pin (m).
    pub boom_com_along_m: f64,
    /// Boom COM normal to the chord (m).
    pub boom_com_normal_m: f64,
    /// Boom inertia about its COM, axis normal to the plane (kg·m²).
    pub boom_inertia_kg_m2: f64,
    /// Arm mass including its cylinder (kg).
    pub arm_mass_kg: f64,
    /// Arm COM along the chord from the arm pin (m).
    pub arm_com_along_m: f64,
    /// Arm COM normal to the chord (m).
    pub arm_com_normal_m: f64,
    /// Arm inertia about its COM (kg·m²).
    pub arm_inertia_kg_m2: f64,
    /// Grapple mass, a point mass at the grapple pin (kg).
    pub grapple_mass_kg: f64,
    /// Upper structure (house, counterweight, cab, engine) about the swing axis (kg·m²).
    pub house_inertia_kg_m2: f64,
    /// Time over which an attached or released payload is ramped in or out (s).
    pub payload_ramp_s: f64,
    /// Largest payload accepted by `set_payload` (kg).
    pub max_payload_kg: f64,
}

impl BodiesConfig {
    fn validate(&self, p: &str) -> Result<(), Error> {
        range(p, "boom_mass_kg", self.boom_mass_kg, 100.0, 2e4)?;
        range(p, "boom_com_along_m", self.boom_com_along_m, 0.1, 10.0)?;
        range(p, "boom_com_normal_m", self.boom_com_normal_m, -2.0, 2.0)?;
        range(p, "boom_inertia_kg_m2", self.boom_inertia_kg_m2, 1.0, 1e6)?;
        range(p, "arm_mass_kg", self.arm_mass_kg, 50.0, 1e4)?;
        range(p, "arm_com_along_m", self.arm_com_along_m, 0.0, 6.0)?;
        range(p, "arm_com_normal_m", self.arm_com_normal_m, -2.0, 2.0)?;
        range(p, "arm_inertia_kg_m2", self.arm_inertia_kg_m2, 1.0, 1e5)?;
        range(p, "grapple_mass_kg", self.grapple_mass_kg, 0.0, 5e3)?;
        range(p, "house_inertia_kg_m2", self.house_inertia_kg_m2, 1e3, 1e7)?;
        range(p, "payload_ramp_s", self.payload_ramp_s, 0.01, 5.0)?;
        range(p, "max_payload_kg", self.max_payload_kg, 0.0, 2e4)
    }
}

/// A hydraulic cylinder (or `count` identical ones in parallel) and its pin triangle.
///
/// The triangle: the joint pin, the cylinder base pin at `base_distance_m` from it and the
/// rod-eye pin at `rod_eye_distance_m`. Pin-to-pin length `L(θ)` follows from the law of
/// cosines; `retracted_length_m` and `retracted_joint_angle_deg` fix the angular offset.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CylinderConfig {
    /// Identical cylinders in parallel (boom: 2).
    pub count: u32,
    /// Bore diameter (m).
    pub bore_m: f64,
    /// Rod diameter (m).
    pub rod_m: f64,
    /// Stroke (m).
    pub stroke_m: f64,
    /// Joint pin → cylinder base pin (m).
    pub base_distance_m: f64,
    /// Joint pin → rod-eye pin (m).
    pub rod_eye_distance_m: f64,
    /// Pin-to-pin length fully retracted (m).
    pub retracted_length_m: f64,
    /// Joint angle (contract convention) with the cylinder fully retracted (deg).
    pub retracted_joint_angle_deg: f64,
    /// Head-side volume at full retraction: cylinder end, valve, hose, per cylinder (m³).
    pub dead_volume_head_m3: f64,
    /// Rod-side volume at full extension, per cylinder (m³).
    pub dead_volume_rod_m3: f64,
    /// Part of each dead volume that is flexible hose (m³).
    pub hose_volume_m3: f64,
    /// Internal leakage across the piston, per cylinder (m³/(s·Pa)).
    pub leakage_m3_s_pa: f64,
    /// Seal friction preload, per cylinder (N).
    pub friction_preload_n: f64,
    /// Pressure-dependent Coulomb friction per unit of (p_A + p_B), per cylinder (N/Pa).
    pub friction_per_pa_n: f64,
    /// Breakaway-to-Coulomb friction ratio.
    pub friction_breakaway_ratio: f64,
    /// Stribeck velocity (m/s).
    pub friction_breakaway_velocity_m_s: f64,
    /// Velocity scale of the tanh that regularises the Coulomb sign (m/s).
    pub friction_tanh_velocity_m_s: f64,
    /// Viscous friction, per cylinder (N·s/m).
    pub friction_viscous_n_s_m: f64,
    /// Length of the end cushions at each end (m).
    pub cushion_length_m: f64,
    /// Cushion damping reached at the very end, per cylinder (N·s/m).
    pub cushion_damping_n_s_m: f64,
    /// Contact stiffness past the end of stroke, per cylinder (N/m).
    pub stop_stiffness_n_m: f64,
    /// Contact damping past the end of stroke, per cylinder (N·s/m).
    pub stop_damping_n_s_m: f64,
    /// Port (line) relief cracking pressure (Pa).
    pub port_relief_pa: f64,
    /// Port relief regulation range (Pa).
    pub port_relief_range_pa: f64,
    /// Port relief fully open area (mm²).
    pub port_relief_area_mm2: f64,
}

impl CylinderConfig {
    fn validate(&self, p: &str) -> Result<(), Error> {
        range(p, "count", f64::from(self.count), 1.0, 4.0)?;
        range(p, "bore_m", self.bore_m, 0.03, 0.4)?;
        range(p, "rod_m", self.rod_m, 0.01, self.bore_m * 0.95)?;
        range(p, "stroke_m", self.stroke_m, 0.1, 3.0)?;
        range(p, "base_distance_m", self.base_distance_m, 0.1, 10.0)?;
        range(p, "rod_eye_distance_m", self.rod_eye_distance_m, 0.1, 10.0)?;
        let (a, b) = (self.base_distance_m, self.rod_eye_distance_m);
        // The triangle must close over the whole stroke, away from the flat (0° / 180°)
        // configurations where the moment arm vanishes.
        range(
            p,
            "retracted_length_m",
            self.retracted_length_m,
            (a - b).abs() * 1.02,
            (a + b) * 0.98 - self.stroke_m,
        )?;
        range(
            p,
            "retracted_joint_angle_deg",
            self.retracted_joint_angle_deg,
            -180.0,
            180.0,
        )?;
        range(
            p,
            "dead_volume_head_m3",
            self.dead_volume_head_m3,
            1e-4,
            0.02,
        )?;
        range(p, "dead_volume_rod_m3", self.dead_volume_rod_m3, 1e-4, 0.02)?;
        range(
            p,
            "hose_volume_m3",
            self.hose_volume_m3,
            0.0,
            self.dead_volume_head_m3.min(self.dead_volume_rod_m3),
        )?;
        range(p, "leakage_m3_s_pa", self.leakage_m3_s_pa, 0.0, 1e-11)?;
        range(p, "friction_preload_n", self.friction_preload_n, 0.0, 1e5)?;
        range(p, "friction_per_pa_n", self.friction_per_pa_n, 0.0, 1e-2)?;
        range(
            p,
            "friction_breakaway_ratio",
            self.friction_breakaway_ratio,
            1.0,
            3.0,
        )?;
        range(
            p,
            "friction_breakaway_velocity_m_s",
            self.friction_breakaway_velocity_m_s,
            1e-4,
            0.5,
        )?;
        range(
            p,
            "friction_tanh_velocity_m_s",
            self.friction_tanh_velocity_m_s,
            1e-5,
            0.1,
        )?;
        range(
            p,
            "friction_viscous_n_s_m",
            self.friction_viscous_n_s_m,
            0.0,
            1e6,
        )?;
        range(
            p,
            "cushion_length_m",
            self.cushion_length_m,
            0.0,
            self.stroke_m * 0.2,
        )?;
        range(
            p,
            "cushion_damping_n_s_m",
            self.cushion_damping_n_s_m,
            0.0,
            1e9,
        )?;
        range(p, "stop_stiffness_n_m", self.stop_stiffness_n_m, 1e6, 1e11)?;
        range(p, "stop_damping_n_s_m", self.stop_damping_n_s_m, 0.0, 1e9)?;
        range(p, "port_relief_pa", self.port_relief_pa, 1e6, 6e7)?;
        range(
            p,
            "port_relief_range_pa",
            self.port_relief_range_pa,
            1e4,
            5e6,
        )?;
        range(
            p,
            "port_relief_area_mm2",
            self.port_relief_area_mm2,
            1.0,
            2000.0,
        )
    }
}

/// `[plant.swing_drive]`: hydraulic swing motor, reduction, brake.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SwingDriveConfig {
    /// Motor displacement (cm³/rev).
    pub motor_displacement_cc: f64,
    /// Total reduction, motor revolutions per house revolution.
    pub gear_ratio: f64,
    /// Oil volume of each motor port line (m³).
    pub line_volume_m3: f64,
    /// Part of each line volume that is flexible hose (m³).
    pub hose_volume_m3: f64,
    /// Cross-port leakage of the motor (m³/(s·Pa)).
    pub leakage_m3_s_pa: f64,
    /// Crossover relief cracking pressure, each port to the other (Pa).
    pub crossover_relief_pa: f64,
    /// Crossover relief regulation range (Pa).
    pub crossover_relief_range_pa: f64,
    /// Crossover relief fully open area (mm²).
    pub crossover_relief_area_mm2: f64,
    /// Viscous friction at the swing axis (N·m·s/rad).
    pub viscous_n_m_s_rad: f64,
    /// Coulomb friction at the swing axis (N·m).
    pub coulomb_n_m: f64,
    /// Velocity scale of the Coulomb tanh (rad/s).
    pub coulomb_tanh_rad_s: f64,
    /// Holding brake capacity at the swing axis (N·m).
    pub brake_torque_n_m: f64,
    /// Time the swing spool must sit in neutral before the brake engages (s).
    pub brake_engage_delay_s: f64,
    /// The brake engages only below this swing speed (rad/s).
    pub brake_speed_threshold_rad_s: f64,
}

impl SwingDriveConfig {
    fn validate(&self, p: &str) -> Result<(), Error> {
        range(
            p,
            "motor_displacement_cc",
            self.motor_displacement_cc,
            10.0,
            1000.0,
        )?;
        range(p, "gear_ratio", self.gear_ratio, 10.0, 1000.0)?;
        range(p, "line_volume_m3", self.line_volume_m3, 1e-4, 0.02)?;
        range(
            p,
            "hose_volume_m3",
            self.hose_volume_m3,
            0.0,
            self.line_volume_m3,
        )?;
        range(p, "leakage_m3_s_pa", self.leakage_m3_s_pa, 0.0, 1e-10)?;
        range(p, "crossover_relief_pa", self.crossover_relief_pa, 5e6, 5e7)?;
        range(
            p,
            "crossover_relief_range_pa",
            self.crossover_relief_range_pa,
            1e4,
            5e6,
        )?;
        range(
            p,
            "crossover_relief_area_mm2",
            self.crossover_relief_area_mm2,
            1.0,
            2000.0,
        )?;
        range(p, "viscous_n_m_s_rad", self.viscous_n_m_s_rad, 0.0, 1e6)?;
        range(p, "coulomb_n_m", self.coulomb_n_m, 0.0, 1e5)?;
        range(p, "coulomb_tanh_rad_s", self.coulomb_tanh_rad_s, 1e-5, 0.1)?;
        range(p, "brake_torque_n_m", self.brake_torque_n_m, 0.0, 1e7)?;
        range(
            p,
            "brake_engage_delay_s",
            self.brake_engage_delay_s,
            0.0,
            30.0,
        )?;
        range(
            p,
            "brake_speed_threshold_rad_s",
            self.brake_speed_threshold_rad_s,
            1e-4,
            0.5,
        )
    }
}

/// `[plant.valves]`: one closed-centre proportional section per actuator.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ValvesConfig {
    /// Swing section.
    pub swing: ValveSectionConfig,
    /// Boom section (both boom spools in confluence, lumped).
    pub boom: ValveSectionConfig,
    /// Arm section (both arm spools in confluence, lumped).
    pub arm: ValveSectionConfig,
}

/// A closed-centre 4/3 proportional section with a load-holding check in its P line.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ValveSectionConfig {
    /// Fully open P→A / P→B metering area (mm²).
    pub supply_area_mm2: f64,
    /// Fully open A→T / B→T metering area (mm²).
    pub return_area_mm2: f64,
    /// Leakage area of every closed metering edge (mm²).
    pub leak_area_mm2: f64,
    /// Dead zone (spool overlap) as a fraction of the command.
    pub dead_zone: f64,
    /// Width of the quadratic blend that smooths the dead-zone corner (fraction of command).
    pub dead_zone_smoothing: f64,
    /// Main-spool first-order time constant (s).
    pub spool_time_constant_s: f64,
    /// Metering area ∝ opening^exponent (progressive notches).
    pub opening_exponent: f64,
    /// Pump displacement this section asks for at full extend stroke (fraction of the maximum).
    pub pump_demand_extend: f64,
    /// Pump displacement this section asks for at full retract stroke (fraction of the maximum).
    pub pump_demand_retract: f64,
    /// Load-holding check valve: pressure drop over which it opens fully (Pa).
    pub check_opening_pa: f64,
    /// Anti-cavitation make-up check from tank: fully open area (mm²).
    pub makeup_area_mm2: f64,
}

impl ValveSectionConfig {
    fn validate(&self, p: &str) -> Result<(), Error> {
        range(p, "supply_area_mm2", self.supply_area_mm2, 1.0, 2000.0)?;
        range(p, "return_area_mm2", self.return_area_mm2, 1.0, 3000.0)?;
        range(p, "leak_area_mm2", self.leak_area_mm2, 0.0, 0.1)?;
        range(p, "dead_zone", self.dead_zone, 0.0, 0.5)?;
        range(
            p,
            "dead_zone_smoothing",
            self.dead_zone_smoothing,
            1e-4,
            0.1,
        )?;
        range(
            p,
            "spool_time_constant_s",
            self.spool_time_constant_s,
            1e-3,
            0.5,
        )?;
        range(p, "opening_exponent", self.opening_exponent, 1.0, 3.0)?;
        range(p, "pump_demand_extend", self.pump_demand_extend, 0.0, 1.0)?;
        range(p, "pump_demand_retract", self.pump_demand_retract, 0.0, 1.0)?;
        range(p, "check_opening_pa", self.check_opening_pa, 1e3, 1e6)?;
        range(p, "makeup_area_mm2", self.makeup_area_mm2, 1.0, 2000.0)
    }
}

/// `[plant.pump]`: variable-displacement pump (both pumps of the tandem lumped).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PumpConfig {
    /// Maximum displacement, `L_pump` of the paper's metric E (cm³/rev).
    pub max_displacement_cc: f64,
    /// Minimum (standby) displacement (cm³/rev).
    pub min_displacement_cc: f64,
    /// Swash-plate time constant (s).
    pub time_constant_s: f64,
    /// Swash-plate rate limit (cm³/rev per s).
    pub max_rate_cc_s: f64,
    /// Volumetric loss (m³/(s·Pa)).
    pub leakage_m3_s_pa: f64,
    /// Hydromechanical efficiency (shaft torque = D·p/(2π·η)).
    pub hydromechanical_efficiency: f64,
    /// Total-horsepower control: pump shaft power limited to this fraction of the engine's
    /// torque curve at the current speed.
    pub power_fraction: f64,
}

impl PumpConfig {
    fn validate(&self, p: &str) -> Result<(), Error> {
        range(
            p,
            "max_displacement_cc",
            self.max_displacement_cc,
            10.0,
            1000.0,
        )?;
        range(
            p,
            "min_displacement_cc",
            self.min_displacement_cc,
            0.0,
            self.max_displacement_cc * 0.5,
        )?;
        range(p, "time_constant_s", self.time_constant_s, 1e-3, 1.0)?;
        range(p, "max_rate_cc_s", self.max_rate_cc_s, 1.0, 1e5)?;
        range(p, "leakage_m3_s_pa", self.leakage_m3_s_pa, 0.0, 1e-9)?;
        range(
            p,
            "hydromechanical_efficiency",
            self.hydromechanical_efficiency,
            0.5,
            1.0,
        )?;
        range(p, "power_fraction", self.power_fraction, 0.1, 1.0)
    }
}

/// `[plant.relief]`: main relief at the pump outlet. Its overflow is what the paper's E counts.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ReliefConfig {
    /// Set pressure: fully open here (Pa).
    pub set_pressure_pa: f64,
    /// Regulation (override) range: cracks at `set − range` (Pa).
    pub regulation_range_pa: f64,
    /// Fully open area (mm²).
    pub max_area_mm2: f64,
    /// Leakage area when closed (mm²).
    pub leak_area_mm2: f64,
}

impl ReliefConfig {
    fn validate(&self, p: &str) -> Result<(), Error> {
        range(p, "set_pressure_pa", self.set_pressure_pa, 5e6, 5e7)?;
        range(p, "regulation_range_pa", self.regulation_range_pa, 1e5, 5e6)?;
        range(p, "max_area_mm2", self.max_area_mm2, 10.0, 1e4)?;
        range(p, "leak_area_mm2", self.leak_area_mm2, 0.0, 1.0)
    }
}

/// `[plant.unloading]`: the path that dumps standby flow at neutral (the valve block's centre
/// bypass), closed progressively by any spool stroke.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct UnloadingConfig {
    /// Area with every spool in neutral (mm²).
    pub neutral_area_mm2: f64,
    /// Effective spool opening at which the bypass is fully closed.
    pub closed_at_opening: f64,
}

impl UnloadingConfig {
    fn validate(&self, p: &str) -> Result<(), Error> {
        range(p, "neutral_area_mm2", self.neutral_area_mm2, 0.1, 500.0)?;
        range(p, "closed_at_opening", self.closed_at_opening, 0.01, 1.0)
    }
}

/// `[plant.engine]`: diesel engine with an isochronous governor and a torque curve.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct EngineConfig {
    /// Low / medium / high gear speeds (rpm).
    pub gears_rpm: [f64; 3],
    /// Idle speed, used when no valid TSC1 arrives (rpm).
    pub idle_rpm: f64,
    /// Highest speed the governor accepts (rpm).
    pub max_rpm: f64,
    /// Engine plus pump rotating inertia (kg·m²).
    pub inertia_kg_m2: f64,
    /// Governor proportional gain (N·m per rad/s).
    pub governor_kp_n_m_s_rad: f64,
    /// Governor integral gain (N·m per rad).
    pub governor_ki_n_m_rad: f64,
    /// Speed set-point slew rate (rpm/s).
    pub setpoint_rate_rpm_s: f64,
    /// Torque curve: speeds (rpm), ascending.
    pub torque_curve_rpm: Vec<f64>,
    /// Torque curve: full-load torque at those speeds (N·m).
    pub torque_curve_n_m: Vec<f64>,
    /// Accessory load: fan, alternator, pilot pump (N·m).
    pub accessory_torque_n_m: f64,
    /// The engine's own friction and pumping losses (N·m): what slows it when the governor
    /// cuts fuel.
    pub friction_torque_n_m: f64,
}

impl EngineConfig {
    fn validate(&self, p: &str) -> Result<(), Error> {
        range(p, "idle_rpm", self.idle_rpm, 400.0, 1500.0)?;
        range(p, "max_rpm", self.max_rpm, self.idle_rpm, 3500.0)?;
        for (i, g) in self.gears_rpm.iter().enumerate() {
            range(
                p,
                &format!("gears_rpm[{i}]"),
                *g,
                self.idle_rpm,
                self.max_rpm,
            )?;
        }
        if !(self.gears_rpm[0] < self.gears_rpm[1] && self.gears_rpm[1] < self.gears_rpm[2]) {
            return Err(Error::rule(
                &format!("{p}.gears_rpm"),
                format!("{:?}", self.gears_rpm),
                "must be strictly ascending (low < medium < high)",
            ));
        }
        range(p, "inertia_kg_m2", self.inertia_kg_m2, 0.1, 50.0)?;
        range(
            p,
            "governor_kp_n_m_s_rad",
            self.governor_kp_n_m_s_rad,
            0.1,
            1e4,
        )?;
        range(p, "governor_ki_n_m_rad", self.governor_ki_n_m_rad, 0.0, 1e5)?;
        range(
            p,
            "setpoint_rate_rpm_s",
            self.setpoint_rate_rpm_s,
            10.0,
            1e5,
        )?;
        range(
            p,
            "accessory_torque_n_m",
            self.accessory_torque_n_m,
            0.0,
            500.0,
        )?;
        range(
            p,
            "friction_torque_n_m",
            self.friction_torque_n_m,
            0.0,
            500.0,
        )?;
        let n = self.torque_curve_rpm.len();
        if !(2..=32).contains(&n) || self.torque_curve_n_m.len() != n {
            return Err(Error::rule(
                &format!("{p}.torque_curve_rpm"),
                format!("{n} points, {} torques", self.torque_curve_n_m.len()),
                "needs 2 to 32 speeds and as many torques",
            ));
        }
        for i in 0..n {
            range(
                p,
                &format!("torque_curve_rpm[{i}]"),
                self.torque_curve_rpm[i],
                0.0,
                5000.0,
            )?;
            range(
                p,
                &format!("torque_curve_n_m[{i}]"),
                self.torque_curve_n_m[i],
                0.0,
                1e4,
            )?;
            if i > 0 && self.torque_curve_rpm[i] <= self.torque_curve_rpm[i - 1] {
                return Err(Error::rule(
                    &format!("{p}.torque_curve_rpm[{i}]"),
                    self.torque_curve_rpm[i],
                    "speeds must be strictly ascending",
                ));
            }
        }
        if self.torque_curve_rpm[0] > self.idle_rpm || self.torque_curve_rpm[n - 1] < self.max_rpm {
            return Err(Error::rule(
                &format!("{p}.torque_curve_rpm"),
                format!("{:?}", self.torque_curve_rpm),
                "must span idle_rpm … max_rpm",
            ));
        }
        Ok(())
    }
}

/// `[plant.sensors]`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SensorsConfig {
    /// Inclinometer on the boom.
    pub boom_inclinometer: InclinometerConfig,
    /// Inclinometer on the arm.
    pub arm_inclinometer: InclinometerConfig,
    /// White noise on the reported engine speed (rpm, 1 σ).
    pub engine_speed_noise_rpm: f64,
}

impl SensorsConfig {
    fn validate(&self, p: &str) -> Result<(), Error> {
        self.boom_inclinometer
            .validate(&format!("{p}.boom_inclinometer"))?;
        self.arm_inclinometer
            .validate(&format!("{p}.arm_inclinometer"))?;
        range(
            p,
            "engine_speed_noise_rpm",
            self.engine_speed_noise_rpm,
            0.0,
            100.0,
        )
    }
}

/// A gravity-referenced pitch sensor on one link.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct InclinometerConfig {
    /// Reading minus the link chord's true pitch, from how the sensor sits on the link (deg).
    pub mount_offset_deg: f64,
    /// White noise (deg, 1 σ).
    pub noise_std_deg: f64,
    /// Internal low-pass filter time constant (s).
    pub filter_time_constant_s: f64,
}

impl InclinometerConfig {
    fn validate(&self, p: &str) -> Result<(), Error> {
        range(p, "mount_offset_deg", self.mount_offset_deg, -180.0, 180.0)?;
        range(p, "noise_std_deg", self.noise_std_deg, 0.0, 2.0)?;
        range(
            p,
            "filter_time_constant_s",
            self.filter_time_constant_s,
            0.0,
            1.0,
        )
    }
}

/// `[plant.ecus]`: transmission periods and watchdogs of the virtual devices.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct EcusConfig {
    /// Boom and arm inclinometer period (ms).
    pub inclinometer_period_ms: u32,
    /// Swing encoder period (ms).
    pub encoder_period_ms: u32,
    /// EEC1 period (ms).
    pub eec1_period_ms: u32,
    /// Valve estimated-flow period (ms).
    pub estimated_flow_period_ms: u32,
    /// Valve driver: a section with no valid command for this long is blocked (ms).
    pub valve_command_timeout_ms: u32,
    /// Engine: with no valid TSC1 for this long the engine returns to idle (ms).
    pub tsc1_timeout_ms: u32,
}

impl EcusConfig {
    fn validate(&self, p: &str) -> Result<(), Error> {
        let ms = |n: &str, v: u32, lo: f64, hi: f64| range(p, n, f64::from(v), lo, hi);
        ms(
            "inclinometer_period_ms",
            self.inclinometer_period_ms,
            1.0,
            1000.0,
        )?;
        ms("encoder_period_ms", self.encoder_period_ms, 1.0, 1000.0)?;
        ms("eec1_period_ms", self.eec1_period_ms, 1.0, 1000.0)?;
        ms(
            "estimated_flow_period_ms",
            self.estimated_flow_period_ms,
            1.0,
            5000.0,
        )?;
        ms(
            "valve_command_timeout_ms",
            self.valve_command_timeout_ms,
            10.0,
            10000.0,
        )?;
        ms("tsc1_timeout_ms", self.tsc1_timeout_ms, 10.0, 10000.0)
    }
}

/// `[plant.initial]`: the state the simulation starts in (machine at rest, load held).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct InitialConfig {
    /// Swing angle (deg).
    pub swing_deg: f64,
    /// Boom angle (deg).
    pub boom_deg: f64,
    /// Arm angle (deg).
    pub arm_deg: f64,
    /// Engine speed (rpm).
    pub engine_rpm: f64,
    /// Payload already held (kg).
    pub payload_kg: f64,
}

impl InitialConfig {
    fn validate(&self, p: &str, all: &PlantConfig) -> Result<(), Error> {
        range(p, "swing_deg", self.swing_deg, -3600.0, 3600.0)?;
        range(p, "boom_deg", self.boom_deg, -180.0, 180.0)?;
        range(p, "arm_deg", self.arm_deg, -180.0, 180.0)?;
        range(
            p,
            "engine_rpm",
            self.engine_rpm,
            all.engine.idle_rpm,
            all.engine.max_rpm,
        )?;
        range(
            p,
            "payload_kg",
            self.payload_kg,
            0.0,
            all.bodies.max_payload_kg,
        )
    }
}

/// The tables the simulated machine needs, read out of a whole machine TOML: its own
/// `[plant]` and `[kinematics]`, and `[bus]` (owned and validated by `drivers`) for the
/// virtual ECUs' addresses. Other tables are left to their owners.
#[derive(Debug, Clone, Deserialize, PartialEq)]
pub struct MachineTables {
    /// `[plant]`.
    pub plant: PlantConfig,
    /// `[kinematics]`.
    pub kinematics: crate::kinematics::KinematicsConfig,
    /// `[bus]`.
    pub bus: drivers::BusConfig,
}

impl MachineTables {
    /// Parses and validates `[plant]` and `[kinematics]` from the text of a machine TOML.
    ///
    /// # Errors
    /// [`Error::Toml`] for syntax errors, unknown keys or wrong types inside the three tables;
    /// [`Error::Config`] for values out of range; [`Error::Bus`] for an invalid `[bus]`.
    pub fn from_toml_str(text: &str) -> Result<Self, Error> {
        let t: MachineTables = toml::from_str(text)?;
        t.plant.validate()?;
        t.kinematics.validate()?;
        t.bus.validate().map_err(|e| Error::Bus(e.to_string()))?;
        Ok(t)
    }

    /// Reads, parses and validates a machine TOML file.
    ///
    /// # Errors
    /// [`Error::Io`] if the file cannot be read, otherwise as [`MachineTables::from_toml_str`].
    pub fn load(path: &std::path::Path) -> Result<Self, Error> {
        let text = std::fs::read_to_string(path).map_err(|source| Error::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_toml_str(&text)
    }
}
