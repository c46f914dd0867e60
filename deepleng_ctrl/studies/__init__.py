"""Studies over many closed-loop runs: the controller comparison (:mod:`.compare`), the
reachability oracle for missed runs (:mod:`.reachability`), and the main job's report
(:mod:`.report`).  Notes: ``docs/studies.md``."""
