"""Typed configuration of the GDGen fit (paper section 4 and appendix A).

All lengths inside the fit are in *normalised* coordinates x~ = (x - c) / s with c the rest
bounding-box centre and s half its diagonal (so the body fits in the unit ball); the fit
converts handles back to metres when it reports them. Young's moduli are learned as
E~ = E / E_scale (dimensionless, ~1 at init) and reported in Pa as E = E~ * E_scale.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace
from typing import Literal

MaterialInputs = Literal["full", "no_w", "no_g", "no_Wprev", "none"]
Mode = Literal["trajectory", "no_trajectory"]
ENERGY_TRAINS = ("all", "positive", "field", "field_contrast", "none")


@dataclass
class FitConfig:
    """Every knob of :func:`gdgen.fit.fit_gdgen`. Defaults follow the paper's appendix.

    Loss weights (appendix "Experimental details"): recon 1e3, ortho 0.1, energy 1.0,
    1/E 1e2; ``w_contrast`` weights the 1/W(T_neg) term (the paper gives it weight 1).
    """

    # --- mode
    mode: Mode = "trajectory"
    isotropic: bool = False  # True: E = [E_iso, 0, 0, 0] (no directional stiffness)
    # --- eigenmode field f(x; theta_w) -> w in R^J
    n_handles: int = 8  # J learned columns; the constant handle 0 is added on top
    mlp_layers: int = 6  # linear layers (paper: 6-layer MLP, ELU, width 64)
    mlp_width: int = 64
    input_gain: float = 5.0  # MLP input = gain * x~: >1 lets the field form sharp part boundaries sooner
    # --- material field f(x, w, g, W_prev; theta_E) -> E in R^4_+
    material_inputs: MaterialInputs = "full"  # appendix ablation switches
    # "network": the paper's material attention field; "closed_form": per-point E that exactly
    # minimises the same energy + 1/E terms for the fitted motion (gdgen.fit.losses.closed_form_moduli)
    material_mode: str = "network"
    closed_form_power: float = 0.5  # E ~ psi^-p; 1/2 is the minimiser of the paper's terms
    knn: int = 20  # K of the least-squares gradient and of the local attention
    attn_dim: int = 32
    attn_layers: int = 2  # local-kNN + global attention blocks
    n_global_keys: int = 256  # key points (keys/values) of the global attention (seeded subset)
    E_scale: float = 1e5  # Pa: E = exp(net) * E_scale, = E_scale at init
    nu: float = 0.3
    stable: bool = True  # stable Neo-Hookean correction -mu(J-1) (see gdgen.fit.energy); False = paper's form
    axes: tuple = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))  # rows a_k (world)
    wprev_every: int = 25  # steps per "epoch": W_prev is refreshed this often
    # --- losses
    w_recon: float = 1e3
    w_ortho: float = 0.1
    w_energy: float = 1.0
    w_inv_E: float = 1e2
    w_contrast: float = 1.0
    # Dirichlet boundary (experimental, off by default): weight of mean |w_1..J|^2 over the
    # scene's fixed points (which never move), so that the learned modes vanish there and
    # pinning them constrains mainly the constant handle. Measured on cabinet: 1e2 cuts the
    # modes' mean |w| on the fixed body ~10x but did not free the door in simulation and
    # worsened the kinematic fit (Chamfer 1.4e-4 -> 2.4e-4), so it stays 0 for now.
    w_fixed: float = 0.0
    # Dirichlet gate: learned modes exactly 0 on the scene's fixed points (EigenmodeField.set_dirichlet),
    # so the pin removes only the constant handle's DOFs. Off by default: measured
    # (default preset, seed 0; calibrated observed-window L2 / diagonal, static rest in brackets):
    # cabinet off 0.0572, hard gate 0.0568 (kinematic L2 0.0068 -> 0.00046: the door is cut
    # free and sags), ramp 1.5 0.0534 [0.0573]; robot_arm off 0.0451, ramp 1.5 0.0867 [0.1045];
    # two_cube_articulated 0.0191 either way [0.0197]. See docs/results/README.md.
    dirichlet_gate: bool = False
    dirichlet_ramp: float = 0.0  # gate ramp length in median sample spacings (0: a hard cut)
    # joint anchors from the observation (gdgen.fit.anchors; an addition to the paper): non-fixed
    # points that move less than anchor_still x the bbox diagonal over a tracked observed window,
    # if within that distance of a line or of one point, are a joint to the fixed body (hinge / ball joint). When one is
    # found the modes get the hard Dirichlet gate for this fit and the joint's anchor points are
    # pinned in simulation; otherwise the fit is unchanged. Measured (default preset, seed 0,
    # observed-window Chamfer, scripts/compare.py): cabinet 0.0037 (= static) -> 0.0004, rope
    # 0.0193 -> 0.0048; robot_arm (its still link is not a joint), duck, torus: unchanged.
    # The GDGen method keeps a found joint only if it calibrates better than the fit without it
    # (gdgen.method.ReducedMethodConfig.joint_selection).
    joint_anchors: bool = True
    anchor_still: float = 0.02
    # how the joint is found (gdgen.fit.anchors.detect_joint; an addition to the paper):
    # "kinematic", where the still points show no joint, from the rigid motion of the part next
    # to the fixed body (gdgen.fit.anchors.kinematic_joint): a prismatic joint (the part
    # translates on a line; its motion off the line is penalised in simulation,
    # gdgen.sim.system.slide_penalty, and its observed travel is its range,
    # SolverConfig.joint_limits), a hinge / ball joint (it turns about a fixed line / point:
    # anchors there); "still": the still points only. With a joint the modes get the hard
    # Dirichlet gate, so pinning the fixed body leaves the part its DOF; a slide that comes back
    # without a stop (a spring the gate would cut) is no joint. Measured (quick preset, seed 0,
    # with rigid_part_mode and SolverConfig.joint_limits; docs/decisions.md "Joints without still
    # points, ..."): zoo drawer-slide-limit observed Chamfer ratio to static 1.00 -> 0.005, novel
    # 1.00 -> 0.005; cabinet / rope / robot_arm unchanged by this switch alone.
    joint_detection: str = "kinematic"
    # with a joint whose part, every non-fixed point, moves rigidly in the observation
    # (gdgen.fit.anchors.kinematic_joint; not the first link of a chain, which the indicator
    # would cut loose from the next: rope quick observed Chamfer 0.035 -> 0.14), the reduced
    # model gets one more mode, the part's indicator (1 on it, 0 elsewhere, gradient
    # 0): a rigid motion of the part is then exactly a motion of that handle, with no strain
    # (the learned modes vary over the part, so turning it about its hinge strained them and the
    # calibration stiffness held the door back). An addition to the paper. Measured (quick, with
    # joint_limits): zoo door-hinge-z-limit observed ratio 0.585 -> 0.005, novel 0.21 -> 0.007,
    # door-hinge-z-free 1.01 -> 0.075; cabinet observed Chamfer 0.0032 -> 0.0003 (default preset
    # 0.0004 -> 0.0003); pendulum-ball-s0 observed 0.17 -> 0.07, novel 0.04 -> 0.19.
    rigid_part_mode: bool = True
    # which energy terms also train theta_w and T: "all" (the paper: every term trains
    # everything), "positive" (W(T_pos) only; 1/W(T_neg) trains theta_E only), "field" (W(T_pos)
    # trains theta_w, not T), "field_contrast" (both terms train theta_w, not T) or "none" (energy
    # terms train theta_E only; theta_w, T keep training on recon + ortho). Default "none": at the
    # appendix weights and our normalised units, "all" lets W(T_pos) pull the articulated fit
    # towards a rigid one (two-part test: recon 2e-4 -> 1.8e-3 over stage 2, "none": -> 2.3e-4).
    energy_trains_field: str = "none"
    contrast_sigma: float = 0.05  # std of eps (zero-mean; the paper's N(1,0) read as N(0, sigma))
    contrast_gamma: float = 0.1  # alpha_e = 1 - gamma^(e/E_total)
    # "reciprocal": the paper's 1/W(T_neg); "ratio": W(T_pos)/W(T_neg) with W(T_pos) held
    # constant (scale-free in E: it shapes where E is high without pushing all of E up)
    contrast_form: str = "reciprocal"
    contrast_floor: float = 1e-6  # 1/(W_neg + floor): W_neg can approach 0 at alpha_e ~ 0
    # --- schedule (stage 1: recon + ortho; stage 2: full loss)
    steps_stage1: int = 900
    steps_stage2: int = 300
    lr: float = 3e-3  # Adam, networks (paper: 1e-3; 3e-3 converges in our shorter budget)
    lr_handles: float = 1e-2  # Adam, handle quaternions/translations
    lr_decay: float = 0.1  # cosine decay to lr * lr_decay over each stage
    stage2_field_lr: float = 0.1  # field/handle lr factor in stage 2 (= lr_decay: continues where stage 1 ended)
    # stage 1 may stop early (available, off by default): checked every stage1_stop_window
    # steps (from the second window on) on the mean recon loss of the last window, it stops
    # when that is <= stage1_stop_frac^2 x the recon loss of the rest shape (the fit then
    # explains the observed motion to ~stage1_stop_frac of its rms size) or improved by less
    # than stage1_stop_plateau (relative) on the window before. 0 windows: always steps_stage1.
    # Measured with window 50, frac 0.01 (default preset, seed 0): cabinet_2000 stops after 550
    # steps, ~8 CPU s less, but the Chamfer is worse (observed +7 %, novel +21 %; cabinet
    # observed +26 %, future +27 %), so it stays off (docs/decisions.md "Fit and calibration cost")
    stage1_stop_window: int = 0
    stage1_stop_frac: float = 0.01
    stage1_stop_plateau: float = 0.02
    # --- sub-sampling (per step, seeded)
    batch_points: int = 512  # points in the reconstruction term
    batch_frames: int = 32  # frames per step (recon and energy)
    cubature_points: int = 256  # points in the energy terms
    energy_frames: int = 8  # of the step's frames, this many enter the energy terms
    chamfer_points: int = 512  # observed points per untracked frame in the Chamfer term
    # --- no-trajectory (Simplicits-like) mode
    notraj_sigma: float = 0.1  # std of the random affine handle perturbations (normalised)
    notraj_w_ortho: float = 100.0
    notraj_samples: int = 8  # random handle perturbations per step
    notraj_orthonormalize: bool = True  # final linear orthonormalisation of w (same affine subspace)
    steps_notraj: int = 800
    notraj_input_gain: float = 1.0  # smooth (low-frequency) modes, as Simplicits
    # --- misc
    dtype: str = "float32"  # training precision; evaluation for the reduced model is float64
    # Torch intra-op threads; 0: automatic, $OMP_NUM_THREADS where set (the parallel runners set
    # it to the CPUs a task holds), else every CPU this process may run on. 1 by default: on an
    # idle 2-core box 2 threads fit cabinet_2000 (default preset) in 15.3 s against 17.0 s with
    # the same losses, but beside a pytest run (2 busy threads) the duck fit took 68 s and 349 s
    # in two runs (OpenMP threads waiting for a core); one thread degrades gracefully. The same seed
    # and thread count give the same fit
    threads: int = 1
    init_w_std: float = 0.3  # std of the last-layer init of the eigenmode MLP

    def __post_init__(self):
        """Reject nonsense values up front (one ValueError naming the field)."""
        import math

        def bad(name, expected):  # noqa: E306
            raise ValueError(f"FitConfig.{name}: expected {expected} (got {getattr(self, name)!r})")

        for name in ("n_handles", "mlp_layers", "mlp_width", "knn", "attn_dim", "n_global_keys", "wprev_every",
                     "batch_points", "batch_frames", "cubature_points", "chamfer_points"):
            v = getattr(self, name, 1)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                bad(name, "an integer >= 1")
        for name in ("steps_stage1", "steps_stage2", "steps_notraj", "attn_layers", "stage1_stop_window", "threads"):
            v = getattr(self, name, 0)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                bad(name, "an integer >= 0")
        for name in ("lr", "lr_handles", "E_scale", "input_gain"):
            v = getattr(self, name, 1.0)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                bad(name, "a finite number > 0")
        if self.energy_trains_field not in ENERGY_TRAINS:
            bad("energy_trains_field", " / ".join(map(repr, ENERGY_TRAINS)))
        if self.contrast_form not in ("reciprocal", "ratio"):
            bad("contrast_form", "'reciprocal' or 'ratio'")
        if self.material_mode not in ("network", "closed_form"):
            bad("material_mode", "'network' or 'closed_form'")
        if not (isinstance(self.closed_form_power, (int, float)) and 0 < self.closed_form_power <= 4):
            bad("closed_form_power", "a number in (0, 4]")
        if not (isinstance(self.nu, (int, float)) and 0.0 <= self.nu < 0.5):
            bad("nu", "a Poisson ratio in [0, 0.5)")
        for name in ("stage1_stop_frac", "stage1_stop_plateau"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0 <= v < 1):
                bad(name, "a number in [0, 1)")
        if not (isinstance(self.anchor_still, (int, float)) and math.isfinite(self.anchor_still)
                and 0 < self.anchor_still < 1):
            bad("anchor_still", "a fraction of the bbox diagonal in (0, 1)")
        if self.joint_detection not in ("kinematic", "still"):
            bad("joint_detection", "'kinematic' or 'still'")

    @staticmethod
    def preset(name: str = "default", **overrides) -> "FitConfig":
        """``"default"`` (the paper's setting at this machine's budget) or ``"quick"``
        (tiny budgets for smoke tests: ~1-3 s on a ~500-point scene)."""
        if name == "default":
            cfg = FitConfig()
        elif name == "quick":
            cfg = FitConfig(
                n_handles=4, mlp_layers=4, mlp_width=32, attn_layers=1, attn_dim=16,
                steps_stage1=150, steps_stage2=60, steps_notraj=100, batch_points=256,
                cubature_points=128, batch_frames=4, chamfer_points=256, n_global_keys=64,
                wprev_every=10, lr=1e-2,
            )
        else:
            raise ValueError(f"unknown FitConfig preset '{name}' (use 'default' or 'quick')")
        return cfg.update(overrides) if overrides else cfg

    def update(self, overrides: dict) -> "FitConfig":
        names = {f.name for f in fields(self)}
        bad = [k for k in overrides if k not in names]
        if bad:
            raise ValueError(f"unknown FitConfig field(s) {bad}; known: {sorted(names)}")
        ov = dict(overrides)
        if "axes" in ov:
            ov["axes"] = tuple(tuple(float(v) for v in row) for row in ov["axes"])
        return replace(self, **ov)

    @staticmethod
    def coerce(config: "FitConfig | dict | None") -> "FitConfig":
        """FitConfig from a FitConfig, None (default) or a dict of overrides (key
        ``"preset"`` picks the base preset)."""
        if config is None:
            return FitConfig()
        if isinstance(config, FitConfig):
            return config
        if isinstance(config, dict):
            ov = dict(config)
            base = ov.pop("preset", "default")
            return FitConfig.preset(base, **ov)
        raise TypeError(f"config must be FitConfig, dict or None, got {type(config).__name__}")

    def to_dict(self) -> dict:
        return asdict(self)
