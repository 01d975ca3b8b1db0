"""The stages, one LightningModule each, run as ``python train.py <fit|validate|test> --config <stage>.yaml``.

- :class:`roxdrive.stages.pretrain.PlannerPretrainModule` — imitation pre-training (Alg. 1 line 1, Eq. 12 form).
- :class:`roxdrive.stages.avfe.AVFEModule` — the Action-Vision Faithfulness Evaluator (Eqs. 3–6, Alg. 2).
- :class:`roxdrive.stages.grpo.GRPOModule` — scene-level closed-loop GRPO (Eqs. 7–13, Alg. 1).
- :class:`roxdrive.stages.evaluation.ClosedLoopEvalModule` — closed-loop evaluation (Sec. Experiments).

Configs name them by full class path, so importing this package loads none of them.
"""
