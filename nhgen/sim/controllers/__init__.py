"""Controllers on the generated laws: USV setpoint and tracking (:mod:`.usv`), robot laws
(:mod:`.laws`), reference generators (:mod:`.reference`), obstacle avoidance (:mod:`.avoidance`) and
gain handling against the manifests (:mod:`.gains`)."""
