"""Hook specifications: the written contract between the tasai kernel and its plugins.

Every hook is a *registration* hook: it is called once when the registry is built, takes no
arguments, and returns an iterable of typed spec records from :mod:`tasai.specs`.  All results are
collected; a name must be unique within its kind across every plugin (a clash is an error naming both
plugins).  Build nothing heavy here: put imports of large packages inside the spec's ``factory``.

Plugins implement hooks with ``from tasai.api import hookimpl`` and are found through the ``tasai``
entry-point group::

    [project.entry-points.tasai]
    my_backend = "my_package.tasai_plugin"
"""
from __future__ import annotations

from typing import Iterable

import pluggy

from tasai.specs import (AuditorSpec, BackendSpec, DataReaderSpec, DiscoveryPolicySpec, InstrumentDriverSpec,
                         LLMProviderSpec, RefinementPolicySpec, SequencerSpec)

hookspec = pluggy.HookspecMarker("tasai")
hookimpl = pluggy.HookimplMarker("tasai")

# --------------------------------------------------------------------------------------------------
# physics
# --------------------------------------------------------------------------------------------------


@hookspec
def tasai_forward_backends() -> Iterable[BackendSpec]:
    """Register forward backends: calculators that turn parameters and (h, k, l) points into spin-wave
    modes (energies and spectral weights).

    ``factory(model, **options)`` returns a :class:`tasai.physics.backend.ForwardModel`.  ``models`` lists the
    model names the backend offers; a config selects one with ``backend = "NAME"`` and
    ``model = "MODEL"``.

    :return: An iterable of :class:`tasai.specs.BackendSpec`.

    **Example:**

    .. code-block:: python

        from tasai.api import hookimpl, BackendSpec

        @hookimpl
        def tasai_forward_backends():
            def factory(model, **options):
                from my_package.models import build   # heavy import happens here
                return build(model, **options)
            yield BackendSpec(name="my_lswt", factory=factory, summary="My LSWT code", models=("chain",))
    """


# --------------------------------------------------------------------------------------------------
# planning
# --------------------------------------------------------------------------------------------------


@hookspec
def tasai_discovery_policies() -> Iterable[DiscoveryPolicySpec]:
    """Register model-agnostic discovery policies (grid, random, Log-GP, ...).

    ``factory(**options)`` returns a :class:`tasai.planning.policy.DiscoveryPolicy`: it proposes points from the
    data alone, never from a Hamiltonian.

    :return: An iterable of :class:`tasai.specs.DiscoveryPolicySpec`.

    **Example:**

    .. code-block:: python

        from tasai.api import hookimpl, DiscoveryPolicySpec

        @hookimpl
        def tasai_discovery_policies():
            yield DiscoveryPolicySpec(name="sobol", factory=SobolPolicy, summary="Scrambled Sobol points")
    """


@hookspec
def tasai_refinement_policies() -> Iterable[RefinementPolicySpec]:
    """Register physics-informed refinement policies that score candidates using the live models.

    ``factory(**options)`` returns a :class:`tasai.planning.policy.RefinementPolicy`.  The same kind serves the optional
    ``mapping`` phase (``[mapping] policy = NAME``; the built-in is ``map_idw``, :mod:`tasai.planning.mapping`).

    :return: An iterable of :class:`tasai.specs.RefinementPolicySpec`.

    **Example:**

    .. code-block:: python

        from tasai.api import hookimpl, RefinementPolicySpec

        @hookimpl
        def tasai_refinement_policies():
            yield RefinementPolicySpec(name="d_optimal", factory=DOptimal, summary="D-optimal design")
    """


@hookspec
def tasai_sequencers() -> Iterable[SequencerSpec]:
    """Register sequencers that choose and order a batch from scored candidates, accounting for motion.

    ``factory(**options)`` returns a :class:`tasai.planning.policy.Sequencer`.

    :return: An iterable of :class:`tasai.specs.SequencerSpec`.

    **Example:**

    .. code-block:: python

        from tasai.api import hookimpl, SequencerSpec

        @hookimpl
        def tasai_sequencers():
            yield SequencerSpec(name="as_given", factory=AsGiven, summary="Keep the policy's order")
    """


# --------------------------------------------------------------------------------------------------
# audit
# --------------------------------------------------------------------------------------------------


@hookspec
def tasai_auditors() -> Iterable[AuditorSpec]:
    """Register auditors: components that, at batch boundaries, choose the next mode and may inject a few
    probes *from the vetted candidate menu only*.

    ``factory(**options)`` returns a :class:`tasai.planning.policy.Auditor`.  Auditors are selected in the config
    (``[audit] auditor = "NAME"``); committees are configured in ``[audit.committee]``.

    ``decide(request)`` gets a :class:`tasai.messages.AuditRequest` (loop state only, never the truth) whose
    ``menu.items`` are the vetted probes; each row's ``G`` maps competitor -> falsification value in nats
    (the expected log-likelihood ratio if that competitor is right: the linear formula, or for a leader with
    free parameters the refit-aware value - see :mod:`tasai.planning.menu`).  It returns an
    :class:`tasai.messages.AuditDecision`; ids not on the menu are dropped and recorded as a fallback.
    ``check()`` (optional) lists problems known before the run that will make decisions fall back (the
    committee: a member without its key); the run reports each as a ``warning`` event when it starts.

    :return: An iterable of :class:`tasai.specs.AuditorSpec`.

    **Example:**

    .. code-block:: python

        from tasai.api import hookimpl, AuditorSpec

        @hookimpl
        def tasai_auditors():
            yield AuditorSpec(name="always_physics", factory=AlwaysPhysics, summary="Never switches mode")
    """


@hookspec
def tasai_llm_providers() -> Iterable[LLMProviderSpec]:
    """Register LLM providers used by the LLM committee auditor.

    ``factory(**options)`` returns a :class:`tasai.planning.providers.Provider` (implement ``_complete``; override
    ``preflight()`` to raise ``ProviderError``, without calling out, when the provider cannot be called - a
    missing key or binary - so the run warns and a benchmark skips its LLM row with that reason).  ``key_env_var`` names the environment variable
    that holds the API key (``None`` for keyless providers).

    :return: An iterable of :class:`tasai.specs.LLMProviderSpec`.

    **Example:**

    .. code-block:: python

        from tasai.api import hookimpl, LLMProviderSpec

        @hookimpl
        def tasai_llm_providers():
            yield LLMProviderSpec(name="mistral", factory=MistralProvider, summary="Mistral API",
                                  key_env_var="MISTRAL_API_KEY", needs_key="mistral")
    """


# --------------------------------------------------------------------------------------------------
# instruments
# --------------------------------------------------------------------------------------------------


@hookspec
def tasai_instrument_drivers() -> Iterable[InstrumentDriverSpec]:
    """Register instrument drivers (the simulated TAS, or a bridge to a facility control system).

    ``factory(config)`` receives the validated :class:`tasai.config.InstrumentConfig` and returns a
    :class:`tasai.instrument.InstrumentDriver`.  A driver must re-validate every request it receives
    and refuse with :class:`tasai.errors.RequestRefused` naming the limit.

    :return: An iterable of :class:`tasai.specs.InstrumentDriverSpec`.

    **Example:**

    .. code-block:: python

        from tasai.api import hookimpl, InstrumentDriverSpec

        @hookimpl
        def tasai_instrument_drivers():
            yield InstrumentDriverSpec(name="nice_bt7", factory=NiceDriver, summary="NICE bridge for BT7")
    """


# --------------------------------------------------------------------------------------------------
# data
# --------------------------------------------------------------------------------------------------


@hookspec
def tasai_data_readers() -> Iterable[DataReaderSpec]:
    """Register readers of facility scan files (the built-ins read HFIR SPICE, ILL ASCII, NICOS, NIST ICE
    and NIST ICP); ``tasai data``, ``tasai fit --data``, ``tasai run --seed-data`` and ``tasai export``
    use every registered reader.

    ``factory()`` returns a :class:`tasai.data.readers.DataReader`: ``sniff(path, head)`` says from the
    file's first 8 kB of text whether the file is of its format (cheap, never raises; the extension alone
    is never enough), ``read(path)`` returns a :class:`tasai.data.readers.ScanFile` or raises
    :class:`tasai.data.readers.DataFileError` naming the line and what was expected.

    :return: An iterable of :class:`tasai.specs.DataReaderSpec`.

    **Example:**

    .. code-block:: python

        from tasai.api import hookimpl, DataReaderSpec

        @hookimpl
        def tasai_data_readers():
            yield DataReaderSpec(name="mylab", factory=MyLabReader, summary="MyLab TAS scan files",
                                 extensions=(".scn",))
    """


HOOK_KINDS = {
    "tasai_forward_backends": "backend",
    "tasai_discovery_policies": "discovery",
    "tasai_refinement_policies": "refinement",
    "tasai_sequencers": "sequencer",
    "tasai_auditors": "auditor",
    "tasai_llm_providers": "provider",
    "tasai_instrument_drivers": "instrument",
    "tasai_data_readers": "reader",
}
