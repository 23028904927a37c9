"""Gain fitting: the numerical core of ``harness tune``.

Pure numerics on arrays (numpy, scipy, cvxpy, python-control); it imports
neither the simulator, the shell nor plotting (tests/test_layers.py):

* ``tuning.sysid``  low-order loop models fitted by least squares (cvxpy)
  from sampled input/output records, with held-out fit figures;
* ``tuning.pid``    PID / cascade design by convex-concave optimisation
  (Hast, Astrom, Bernhardsson, Boyd, ECC 2013), robust over many plants;
  margins and closed-loop stability with python-control (delay by Pade);
* ``tuning.als``    Kalman filter noise fitting by autocovariance least
  squares (Odelson, Rajamani, Rawlings, Automatica 2006).

The shell that flies the identification rollouts and writes the gains file is
``harness/apps/tune.py``; the report's section is ``reports/tuning.py``.
"""
