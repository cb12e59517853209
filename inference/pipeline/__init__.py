"""The pipeline as library code: recordings -> BP-HMM states -> persistent states -> labels ->
observation function -> session counts -> PAC sets -> plan -> certificate.

One entry point for a user's recordings, :func:`learn_pomdp` (no file writes, no truth):

    from inference.pipeline import learn_pomdp
    report, pomdp, extras = learn_pomdp("session.npz", "rewards.json", scale="default")

Modules, one job each: `settings` (scale presets, confidence, epoch rule, planner caps, the
certificate's assumptions), `states` (the block fit, persistent states, labels), `decoders`
(per-state Gaussians, E through the labels, the driver-adapted decoder), `session` (epochs
decoded and counted, calibration from a labelled recording), `certify` (PAC report, sound and
naive certificates), `recordings` (`learn_pomdp`) and `testbed` (measurement only: the
testbed's simulated calibration and the comparisons against its truth).
"""

from inference.pipeline.certify import certify_stage, naive_certificate, pac_stage, product_E_set
from inference.pipeline.decoders import (
    driver_adapted_gaussians,
    label_confusion,
    learned_gaussians,
    ml_confusion,
    new_driver_gaussians,
    observation_stage,
    state_gaussians,
    to_labels,
)
from inference.pipeline.recordings import (
    SKIPPED_TRUTH_STAGES,
    LearnedPOMDP,
    MissingRewardsError,
    learn_pomdp,
    load_rewards,
    parse_rewards,
    testbed_rewards,
)
from inference.pipeline.session import (
    DATA_COLUMNS,
    calibration_epochs_needed,
    data_calibration,
    epochs_of,
    session_stage,
)
from inference.pipeline.settings import (
    CERTIFICATE_ASSUMPTIONS,
    DELTA,
    EPOCH_RULE,
    PLAN_SEARCH,
    SCALE_SETTINGS,
    SCALES,
    STAGES,
    check_block_frames,
    check_scale,
    report_stage,
    scale_settings,
)
from inference.pipeline.states import (
    SELECTION_METHOD,
    bp_config_of,
    fit_convergence,
    fit_states,
    left_out_states,
    load_labels,
    parse_labels,
    select_sequence_effects,
)

__all__ = [
    "CERTIFICATE_ASSUMPTIONS",
    "DATA_COLUMNS",
    "DELTA",
    "EPOCH_RULE",
    "PLAN_SEARCH",
    "SCALES",
    "SCALE_SETTINGS",
    "SELECTION_METHOD",
    "SKIPPED_TRUTH_STAGES",
    "STAGES",
    "LearnedPOMDP",
    "MissingRewardsError",
    "bp_config_of",
    "calibration_epochs_needed",
    "certify_stage",
    "check_block_frames",
    "check_scale",
    "data_calibration",
    "driver_adapted_gaussians",
    "epochs_of",
    "fit_convergence",
    "fit_states",
    "label_confusion",
    "learn_pomdp",
    "learned_gaussians",
    "ml_confusion",
    "left_out_states",
    "load_labels",
    "load_rewards",
    "naive_certificate",
    "new_driver_gaussians",
    "observation_stage",
    "pac_stage",
    "product_E_set",
    "parse_labels",
    "parse_rewards",
    "report_stage",
    "scale_settings",
    "select_sequence_effects",
    "session_stage",
    "state_gaussians",
    "testbed_rewards",
    "to_labels",
]
