"""gyroid: system identification for differential-mode Coriolis vibratory gyroscopes.

The Python API (docs/api.md)::

    import gyroid
    log = gyroid.read_log("run.csv")
    res = gyroid.fit(log, latitude_deg=50.45, fix={"k": 0.3})
    print(res.summary()); res.plot()
    post = gyroid.sample(res, priors={"k": "normal(0.3,0.01)"}, n_steps=2000)
    table = gyroid.build_lut(gyroid.fit(gyroid.read_log("chamber.csv"), latitude_deg=50.45, fix={"k": 0.3},
                                        temperature_model="poly:auto"))

Where things live (each module holds what its name says):

- the model: `gyroid.params` (`Params`, `Spec`), `gyroid.model` (seed eqs. 12–20 in the `Products`),
  `gyroid.temperature`, `gyroid.noisemodel`, `gyroid.resonator` (the closed-loop simulator);
- the data: `gyroid.log` (the `Log` type and schemas), `gyroid.reduction` (log → plateau statistics);
- the fitters: `gyroid.fitting` (least squares), `gyroid.drift` (the plateau-mean noise model),
  `gyroid.mcmc` (emcee), `gyroid.joint` (ring-down and whole-angle), `gyroid.lut` (tables),
  `gyroid.population` (the fleet: outliers, the population model of the temperature curves);
- the tools: `gyroid.noise`, `gyroid.kalman`, `gyroid.zerosearch`, `gyroid.schedule`, `gyroid.design`;
- the surface: `gyroid.io` (every file read and write), `gyroid.reports` (every document),
  `gyroid.plots` (figures), `gyroid.cli` (the ``gyroid`` command).

Names are imported on first use, so ``import gyroid`` and ``gyroid --help`` stay fast; the numerical
modules enable float64 JAX.
"""

from importlib import import_module
from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("gyroid")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0+unknown"

_EXPORTS = {
    "read_log": "io", "open_log": "io", "LogSource": "io", "read_column_map": "io", "LogFormat": "io",
    "convert_log": "io", "read_fit": "io", "read_lut": "io",
    "Log": "log",
    "plateaus": "reduction", "Plateaus": "reduction", "Segmentation": "reduction",
    "fit": "fitting", "fit_temperature": "fitting", "fit_turntable": "fitting", "FitResult": "fitting",
    "Params": "params", "Spec": "params",
    "Products": "model",
    "ChannelNoise": "noisemodel",
    "sample": ("mcmc", "sample_posterior"), "Posterior": "mcmc",
    "build_lut": ("lut", "build"), "LookupTable": "lut", "apply_lut": ("lut", "apply_table"),
    "temperature_estimates": "lut", "build_lut_with_population": ("lut", "build_with_population"),
    "fit_population": "population", "read_population": "io", "population_plan": "design",
    "analyse_noise": ("noise", "analyse_record"),
    "kalman_replay": ("kalman", "replay"),
    "rehearse_zero_search": ("zerosearch", "rehearse"),
    "plan_schedule": ("schedule", "schedule"), "static_schedule": "schedule",
    "design_plan": ("design", "design"),
    "GyroidError": "errors", "InputError": "errors", "OptionError": "errors",
}
"""Public name → module (or (module, name there)). `__all__` lists them."""

__all__ = sorted(_EXPORTS) + ["__version__"]


def __getattr__(name: str):
    try:
        target = _EXPORTS[name]
    except KeyError:
        raise AttributeError(f"module 'gyroid' has no attribute {name!r}") from None
    module, attr = target if isinstance(target, tuple) else (target, name)
    value = getattr(import_module(f".{module}", __name__), attr)
    globals()[name] = value
    return value


def __dir__():
    return __all__
