//! Playback settings: physics rate, root mode, per-joint PD gains, contacts and the fall rule.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::error::{PlaybackError, Result};

/// How the root link (pelvis) moves.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum RootMode {
    /// The root is pinned where the reference starts; only the joints move.
    Fixed,
    /// The root follows the reference root trajectory: it is a free body driven by stiff motors
    /// without force limit ([`PlaybackConfig::root_gains`]), so the limbs feel its accelerations
    /// as they would in an inertial frame.
    #[default]
    Kinematic,
    /// Full dynamics on a ground plane: nothing holds the root, the humanoid may fall.
    Free,
}

impl std::str::FromStr for RootMode {
    type Err = PlaybackError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "fixed" => Ok(Self::Fixed),
            "kinematic" => Ok(Self::Kinematic),
            "free" => Ok(Self::Free),
            other => Err(PlaybackError::Config(format!("unknown root mode '{other}' (fixed, kinematic, free)"))),
        }
    }
}

/// PD gains of one joint's motor, applied to each of its DoFs.
///
/// Units follow rapier's acceleration-based motor model: the motor imposes
/// `q̈ = stiffness · (q* − q) + damping · (q̇* − q̇)` on the DoF, scaled by the DoF's effective
/// inertia, so one set of gains behaves alike on light and heavy links. It is solved implicitly
/// (inside the velocity solver), so stiff gains stay stable at any physics rate.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct JointGains {
    /// Position gain (1/s²).
    pub stiffness: f64,
    /// Velocity gain (1/s).
    pub damping: f64,
    /// Largest torque the motor may apply (N·m; N for prismatic joints).
    pub max_torque: f64,
}

impl Default for JointGains {
    /// A critically damped 40 Hz servo with a 600 N·m torque limit: stiff enough that the lag
    /// behind an accelerating reference (about `q̈*/stiffness`) stays near 0.01 rad.
    fn default() -> Self {
        let omega = 2.0 * std::f64::consts::PI * 40.0;
        Self { stiffness: omega * omega, damping: 2.0 * omega, max_torque: 600.0 }
    }
}

impl JointGains {
    /// The kinematic root's servo: critically damped at 60 Hz, so the root follows the reference
    /// within about `acceleration / stiffness`. Its limit (20 kN, 20 kN·m) is about 45 g on the
    /// bundled 45 kg humanoid, above what the clips ask (peak 285 m/s² in `roll`), and keeps a jump
    /// in the reference (a loop seam, a glitch in decoded motion) from flinging the body.
    pub fn root_servo() -> Self {
        let omega = 2.0 * std::f64::consts::PI * 60.0;
        Self { stiffness: omega * omega, damping: 2.0 * omega, max_torque: 2e4 }
    }

    fn validate(&self, name: &str) -> Result<()> {
        let ok = |v: f64| v.is_finite() && v >= 0.0;
        if !(ok(self.stiffness) && ok(self.damping) && self.max_torque.is_finite() && self.max_torque > 0.0) {
            return Err(PlaybackError::Config(format!(
                "gains of '{name}' must be finite with stiffness, damping >= 0 and max_torque > 0, got {self:?}"
            )));
        }
        if self.stiffness == 0.0 && self.damping == 0.0 {
            return Err(PlaybackError::Config(format!("gains of '{name}' are both zero: the joint would be limp")));
        }
        Ok(())
    }
}

/// When free-root playback counts as a fall.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FallRule {
    /// The root is more than this far below its reference height (m).
    pub root_drop: f64,
    /// ... for at least this long (s).
    pub duration: f64,
}

impl Default for FallRule {
    fn default() -> Self {
        Self { root_drop: 0.25, duration: 0.2 }
    }
}

/// Everything that shapes a playback run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlaybackConfig {
    /// Physics rate (Hz), independent of the trajectory's rate.
    pub rate: f64,
    /// Root mode.
    pub root: RootMode,
    /// Gains of every joint without an entry in `joint_gains`.
    pub gains: JointGains,
    /// Gains by joint name.
    pub joint_gains: BTreeMap<String, JointGains>,
    /// Gravity (m/s²) along the model's down direction.
    pub gravity: f64,
    /// A ground plane at height 0; `None` means "only in free-root mode".
    pub ground: Option<bool>,
    /// Contacts between links that are not joined directly (adjacent links never collide).
    pub self_collision: bool,
    /// Kinematic root only: gains of the six root motors (`max_torque` bounds force and torque).
    pub root_gains: JointGains,
    /// Rapier's solver iterations (substeps) per step. One is the default: at 240 Hz that is
    /// already rapier's usual 60 Hz × 4 substeps, and every substep rebuilds the dense mass matrix,
    /// which dominates the step time.
    pub solver_iterations: usize,
    /// Projected Gauss-Seidel sweeps inside each solver iteration. They converge the coupled
    /// motor constraints (a stiff root servo and the joint motors share one mass matrix) without
    /// another mass-matrix rebuild, so they are cheap where extra solver iterations are not.
    pub pgs_iterations: usize,
    /// Ground friction coefficient.
    pub friction: f64,
    /// Free-root fall rule.
    pub fall: FallRule,
}

impl Default for PlaybackConfig {
    fn default() -> Self {
        Self {
            rate: 240.0,
            root: RootMode::Kinematic,
            gains: JointGains::default(),
            joint_gains: BTreeMap::new(),
            gravity: 9.81,
            ground: None,
            self_collision: true,
            root_gains: JointGains::root_servo(),
            solver_iterations: 1,
            pgs_iterations: 8,
            friction: 0.9,
            fall: FallRule::default(),
        }
    }
}

impl PlaybackConfig {
    /// Parses a TOML document with any of the fields (the rest keep their defaults) and validates it.
    pub fn from_toml(text: &str) -> Result<Self> {
        let config: Self = toml::from_str(text).map_err(|e| PlaybackError::Config(e.to_string()))?;
        config.validate()?;
        Ok(config)
    }

    /// Gains for the joint called `name`.
    pub fn gains_for(&self, name: &str) -> JointGains {
        self.joint_gains.get(name).copied().unwrap_or(self.gains)
    }

    /// Whether a ground plane is simulated.
    pub fn has_ground(&self) -> bool {
        self.ground.unwrap_or(self.root == RootMode::Free)
    }

    /// Checks every number.
    pub fn validate(&self) -> Result<()> {
        if !(self.rate.is_finite() && self.rate >= 10.0 && self.rate <= 100_000.0) {
            return Err(PlaybackError::Config(format!("physics rate must be in [10, 100000] Hz, got {}", self.rate)));
        }
        if !self.gravity.is_finite() {
            return Err(PlaybackError::Config("gravity must be finite".into()));
        }
        if !(self.friction.is_finite() && self.friction >= 0.0) {
            return Err(PlaybackError::Config("friction must be finite and >= 0".into()));
        }
        if self.solver_iterations == 0 || self.solver_iterations > 100 {
            return Err(PlaybackError::Config("solver_iterations must be in 1..=100".into()));
        }
        if self.pgs_iterations == 0 || self.pgs_iterations > 100 {
            return Err(PlaybackError::Config("pgs_iterations must be in 1..=100".into()));
        }
        if !(self.fall.root_drop > 0.0 && self.fall.duration >= 0.0 && self.fall.root_drop.is_finite()) {
            return Err(PlaybackError::Config("fall rule needs root_drop > 0 and duration >= 0".into()));
        }
        self.gains.validate("default")?;
        self.root_gains.validate("root")?;
        for (name, g) in &self.joint_gains {
            g.validate(name)?;
        }
        Ok(())
    }
}
