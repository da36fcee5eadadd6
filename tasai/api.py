"""The public API for plugins: everything a plugin needs, from one module.

Plugins (the built-ins under ``plugins/`` and third-party distributions alike) import from here and
from nowhere else in tasai::

    from tasai.api import BackendSpec, ForwardModel, Modes, hookimpl

Every name in ``__all__`` is public and stable: it keeps its meaning and signature within a minor
release, and a change goes through one release of ``DeprecationWarning`` first.  The modules these
names are defined in (``tasai.physics.backend``, ``tasai.planning.policy``, ...) are internal and may be reorganised
at any time; so is every name that is not listed here.  ``docs/plugin_hooks.md`` documents the
contract of each plugin kind.

The names are grouped by what they are for:

* registration: the hook marker and the spec records the registration hooks return;
* errors: the exceptions a plugin raises (``UsageError`` and its subclasses end a CLI command with
  exit status 2 and one line);
* the contract of each plugin kind: the base classes and the records they receive and return;
* building blocks: kernel computations the built-in plugins are made of, offered to plugin authors
  (the Log-GP, the candidate-menu contrast, the IDW map, tour optimisation, the counting-noise model,
  the TAS kinematics and resolution, the plugin registry, the magnet description format and presets of
  the LSWT backends, choosing among the window's candidates, motion-aware sequencing, reading facility
  scan files).
"""
from __future__ import annotations

from tasai.config import (CommitteeConfig, InstrumentConfig, NoiseConfig, ObservationConfig, WindowConfig,
                          validate_model, validate_options)
from tasai.data.readers import (CRYSTAL_D, DataFileError, DataReader, Normalisation, ScanFile, common_normalisation,
                                constant, crystal_d, energy_from_k, energy_from_wavelength, find_column,
                                infer_normalisation, lattice_dict, mixed_table, numeric_table, read_paths, read_scan, scan_points)
from tasai.errors import (ConfigError, MissingDependencyError, PluginError, RequestRefused, TasaiError, UsageError,
                          ValidationError, did_you_mean)
from tasai.hookspecs import hookimpl
from tasai.instrument import (InstrumentDriver, InstrumentModel, Position, Reach, Resolution, StatefulDriver,
                              measurements_by_id)
from tasai.integrations import bluesky as bluesky_tools  # ophyd/bluesky are imported only when its functions are called
from tasai.messages import (AuditDecision, AuditRequest, CandidateMenu, Measurement, MeasurementRequest, MenuItem,
                            Provenance)
from tasai.physics import noise
from tasai.physics.backend import ForwardModel, Modes, as_hkl
from tasai.physics.groundstate import minimise as minimise_ground_state
from tasai.physics.magnet import MAGNET_PRESETS, MagnetDescription, MagnetPreset, magnet_preset, parse_magnet_description
from tasai.physics.noise import expected_llr, intensity_from_counts, noise_from_context, predict_sigma
from tasai.physics.observation import NUISANCE, ObservationModel, truth_observation_config
from tasai.physics.tas import TASModel
from tasai.physics.window import Candidates, Cut
from tasai.planning.audit import RULES, RouterOptions, RouterThresholds, decide_rule, deterministic_choice, validate_decision
from tasai.planning.discovery_grid import (boustrophedon_nodes, candidate_proposal, grid_shape, maximin_fill, nearest_candidates,
                                           snapped_sequence, taken_mask, window_normalised)
from tasai.planning.gp import LogGP, last_refit
from tasai.planning.mapping import IDWMapState, map_reference, reference_sigma_e
from tasai.planning.menu import contrast, near_measured
from tasai.planning.policy import (Auditor, Dataset, DiscoveryPolicy, LoopContext, Proposal, RefinementPolicy, ScoredPool,
                                   Sequencer)
from tasai.planning.providers import Provider, ProviderError, ProviderReply, build_members, get_key
from tasai.planning.sequencing import (candidate_position, greedy_rate_order, move_times_from, planning_length, scored_pool_arrays,
                                       tour_reorder)
from tasai.planning.tour import held_karp, improve_tour, move_time_matrix, path_cost
from tasai.plugins import Registry, default_registry, get_plugin_manager
from tasai.run.streams import RunStreams
from tasai.specs import (AuditorSpec, BackendSpec, DataReaderSpec, DiscoveryPolicySpec, InstrumentDriverSpec,
                         LLMProviderSpec, PluginSpec, RefinementPolicySpec, SequencerSpec)

__all__ = [
    # registration
    "hookimpl", "PluginSpec", "BackendSpec", "DiscoveryPolicySpec", "RefinementPolicySpec", "SequencerSpec",
    "AuditorSpec", "LLMProviderSpec", "InstrumentDriverSpec", "DataReaderSpec",
    # errors
    "TasaiError", "UsageError", "ConfigError", "PluginError", "MissingDependencyError", "RequestRefused",
    "ValidationError", "ProviderError", "did_you_mean",
    # options
    "validate_options", "validate_model",
    # backends
    "ForwardModel", "Modes", "as_hkl",
    # planning
    "DiscoveryPolicy", "RefinementPolicy", "Sequencer", "LoopContext", "Dataset", "Proposal", "ScoredPool",
    "Candidates", "Cut",
    # audit
    "Auditor", "AuditRequest", "AuditDecision", "CandidateMenu", "MenuItem", "RULES", "RouterThresholds",
    "RouterOptions", "decide_rule", "deterministic_choice", "validate_decision",
    # LLM providers
    "Provider", "ProviderReply", "get_key", "build_members", "CommitteeConfig",
    # instruments
    "InstrumentDriver", "InstrumentModel", "Position", "Reach", "Resolution", "Measurement", "MeasurementRequest",
    "Provenance", "InstrumentConfig", "ObservationConfig", "WindowConfig", "NoiseConfig", "StatefulDriver",
    "measurements_by_id",
    # building blocks
    "LogGP", "last_refit", "contrast", "near_measured", "IDWMapState", "map_reference", "reference_sigma_e",
    "noise", "noise_from_context", "predict_sigma", "intensity_from_counts", "expected_llr", "NUISANCE", "ObservationModel",
    "truth_observation_config", "TASModel", "held_karp", "improve_tour", "move_time_matrix", "path_cost", "Registry",
    "default_registry", "get_plugin_manager",
    "RunStreams", "bluesky_tools",
    # building blocks: the magnet description format and presets of the LSWT backends
    "MagnetDescription", "parse_magnet_description", "MagnetPreset", "magnet_preset", "MAGNET_PRESETS",
    "minimise_ground_state",
    # building blocks: choosing among the window's candidates (discovery policies)
    "window_normalised", "taken_mask", "nearest_candidates", "snapped_sequence", "grid_shape",
    "boustrophedon_nodes", "maximin_fill", "candidate_proposal",
    # building blocks: motion-aware sequencing
    "scored_pool_arrays", "candidate_position", "move_times_from", "planning_length", "tour_reorder",
    "greedy_rate_order",
    # facility data files: the reader contract, reading by content, and building blocks for readers
    "DataReader", "ScanFile", "Normalisation", "DataFileError", "read_scan", "read_paths", "scan_points",
    "common_normalisation", "numeric_table", "mixed_table", "find_column", "lattice_dict", "crystal_d", "CRYSTAL_D",
    "energy_from_k", "energy_from_wavelength", "constant", "infer_normalisation",
]
