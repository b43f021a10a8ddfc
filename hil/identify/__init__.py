"""``hil identify``: a rig's model found from its encoders (docs/lab.md).

* :mod:`hil.identify.records`: one experiment's samples (``Record``), from a procedure or
  an MCAP log.
* :mod:`hil.identify.experiment`: the two experiments on a card: a free swing with the
  drive off, and a bounded cart excitation (a chirp) with the pendulum hanging.
* :mod:`hil.identify.model`: the project's own nonlinear model (``sim_backend.physics``,
  the equations the simulated rig integrates) simulated for a candidate parameter set.
* :mod:`hil.identify.fit`: the output-error fit (``scipy.optimize.least_squares``),
  confidence intervals from its Jacobian, the fit quality on held-out data.
* :mod:`hil.identify.covariance`: the intervals' covariance, a HAC (Newey-West) sandwich
  that holds for residuals correlated from sample to sample.
* :mod:`hil.identify.report`: the identified ``[model]`` table, what the data cannot
  tell apart, the plots.

May import: the shared modules, ``rig``, ``control``, ``runlog``, ``run``; and of
``sim_backend`` the physics and its parameters, as the *model it fits* (never to start a
card: the card is the backend's, :mod:`hil.rig.backends`).
"""
