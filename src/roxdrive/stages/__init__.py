"""The stages, one LightningModule each, run as ``python train.py <fit|validate|test> --config <stage>.yaml``.

- :class:`roxdrive.stages.pretrain.PlannerPretrainModule` — imitation pre-training (Alg. 1 line 1, Eq. 12 form).
- :class:`roxdrive.stages.avfe.AVFEModule` — the action-vision faithfulness evaluator (Eqs. 3, 5–7, Alg. 2).
- :class:`roxdrive.stages.grpo.GRPOModule` — scene-level closed-loop GRPO (Eqs. 8–13, Alg. 1).
- :class:`roxdrive.stages.evaluation.ClosedLoopEvalModule` — closed-loop evaluation (Sec. 5).

Configs name them by full class path, so importing this package loads none of them.
"""
