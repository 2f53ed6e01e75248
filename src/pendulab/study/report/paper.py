"""What the paper says, claim by claim: the title and the statement each claim of
:mod:`pendulab.study.report.claims` is measured against."""

from __future__ import annotations

__all__ = ["PAPER"]

#: What the paper says: claim id -> (title, statement).
PAPER: dict[str, tuple[str, str]] = {
    "training": (
        "Both controllers stabilise their training model",
        "REINFORCE converges on both the LTI and the lab model; each controller balances "
        "the model it was trained on."),
    "lti_on_lab": (
        "The LTI-trained controller fails on the lab model",
        "Simulated on the lab model, the LTI-trained controller drives the cart past 0.2 m "
        "(section 3.2 figures), while it balances the LTI model."),
    "lab_protocol": (
        "Lab experiments: LTI fails 3 of 5, lab-trained 5 of 5",
        "On the rig, the LTI-trained controller fails in 3 of 5 balancing runs and "
        "chatters in the other 2; the lab-trained one balances in all 5 and rejects taps "
        "of up to about 14 deg."),
    "uncontrolled_sensitivity": (
        "Uncontrolled sensitivity is led by l_p and g",
        "Without control the trajectories are most sensitive to the pendulum length and "
        "gravity (section 4.2)."),
    "complex_step": (
        "Complex step agrees with AD and is faster than JAX",
        "The complex-step and JAX sensitivities agree (relative error < 1e-5) for smooth "
        "systems; the complex step is up to 5x faster than JAX; it fails for ReLU "
        "controllers (the K_t figure)."),
    "dgsm_ranking": (
        "DGSM rankings of the closed loops (Table sensitivity_rankings)",
        "The rankings differ between the LTI- and lab-trained controllers; B_c ranks 5th "
        "with the LTI-trained controller and 9th with the lab-trained one; K_m ranks 2nd "
        "and 5th."),
    "mismatch": (
        "B_c and K_m explain the LTI-trained controller's failure",
        "From the DGSM ranking, the paper suggests that the cart damping B_c (and K_m) "
        "explain why the LTI-trained controller failed on the rig while the lab-trained "
        "one did not (section 4.2)."),
    "transfer": (
        "A trained controller rejects 14 deg taps; robust, symmetric training as the remedy",
        "On the rig the lab-trained controller rejects taps of up to about 14 deg, "
        "recovering faster from counter-clockwise than from clockwise ones (section 3.3); "
        "the conclusion names distributionally robust training and symmetry-aware "
        "networks for controllers that transfer."),
    "roa": (
        "Region of attraction: 33 % / 20 % / 57 % for (a) / (b) / (c)",
        "With adaptive sampling (80,979 samples) the stable fractions are 33 % (LTI-trained "
        "on LTI), 20 % (LTI-trained on lab) and 57 % (lab-trained on lab): c > a > b."),
}
