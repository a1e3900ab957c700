from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Trigger(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    TRIGGER_UNSPECIFIED: _ClassVar[Trigger]
    TRIGGER_SUCCESS: _ClassVar[Trigger]
    TRIGGER_STALE: _ClassVar[Trigger]
    TRIGGER_RESET: _ClassVar[Trigger]

class Source(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    SOURCE_UNSPECIFIED: _ClassVar[Source]
    SOURCE_ORACLE: _ClassVar[Source]
    SOURCE_LLM: _ClassVar[Source]
    SOURCE_CACHE: _ClassVar[Source]
    SOURCE_FALLBACK: _ClassVar[Source]
TRIGGER_UNSPECIFIED: Trigger
TRIGGER_SUCCESS: Trigger
TRIGGER_STALE: Trigger
TRIGGER_RESET: Trigger
SOURCE_UNSPECIFIED: Source
SOURCE_ORACLE: Source
SOURCE_LLM: Source
SOURCE_CACHE: Source
SOURCE_FALLBACK: Source

class Header(_message.Message):
    __slots__ = ("run_id", "sender", "seq", "stamp_ns")
    RUN_ID_FIELD_NUMBER: _ClassVar[int]
    SENDER_FIELD_NUMBER: _ClassVar[int]
    SEQ_FIELD_NUMBER: _ClassVar[int]
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    run_id: str
    sender: str
    seq: int
    stamp_ns: int
    def __init__(self, run_id: _Optional[str] = ..., sender: _Optional[str] = ..., seq: _Optional[int] = ..., stamp_ns: _Optional[int] = ...) -> None: ...

class Array(_message.Message):
    __slots__ = ("name", "dtype", "shape", "data")
    NAME_FIELD_NUMBER: _ClassVar[int]
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    name: str
    dtype: str
    shape: _containers.RepeatedScalarFieldContainer[int]
    data: bytes
    def __init__(self, name: _Optional[str] = ..., dtype: _Optional[str] = ..., shape: _Optional[_Iterable[int]] = ..., data: _Optional[bytes] = ...) -> None: ...

class SubtaskSpec(_message.Message):
    __slots__ = ("name", "option", "target", "requires", "produces", "reward", "agents_required")
    NAME_FIELD_NUMBER: _ClassVar[int]
    OPTION_FIELD_NUMBER: _ClassVar[int]
    TARGET_FIELD_NUMBER: _ClassVar[int]
    REQUIRES_FIELD_NUMBER: _ClassVar[int]
    PRODUCES_FIELD_NUMBER: _ClassVar[int]
    REWARD_FIELD_NUMBER: _ClassVar[int]
    AGENTS_REQUIRED_FIELD_NUMBER: _ClassVar[int]
    name: str
    option: str
    target: str
    requires: _containers.RepeatedScalarFieldContainer[str]
    produces: _containers.RepeatedScalarFieldContainer[str]
    reward: float
    agents_required: int
    def __init__(self, name: _Optional[str] = ..., option: _Optional[str] = ..., target: _Optional[str] = ..., requires: _Optional[_Iterable[str]] = ..., produces: _Optional[_Iterable[str]] = ..., reward: _Optional[float] = ..., agents_required: _Optional[int] = ...) -> None: ...

class ZoneSpec(_message.Message):
    __slots__ = ("name", "display", "x", "y", "w", "h")
    NAME_FIELD_NUMBER: _ClassVar[int]
    DISPLAY_FIELD_NUMBER: _ClassVar[int]
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    W_FIELD_NUMBER: _ClassVar[int]
    H_FIELD_NUMBER: _ClassVar[int]
    name: str
    display: str
    x: int
    y: int
    w: int
    h: int
    def __init__(self, name: _Optional[str] = ..., display: _Optional[str] = ..., x: _Optional[int] = ..., y: _Optional[int] = ..., w: _Optional[int] = ..., h: _Optional[int] = ...) -> None: ...

class WorldSpec(_message.Message):
    __slots__ = ("header", "name", "source_yaml", "sha256", "width", "height", "n_agents", "items", "options", "subtasks", "zones", "display_names", "episode_length")
    class DisplayNamesEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: str
        def __init__(self, key: _Optional[str] = ..., value: _Optional[str] = ...) -> None: ...
    HEADER_FIELD_NUMBER: _ClassVar[int]
    NAME_FIELD_NUMBER: _ClassVar[int]
    SOURCE_YAML_FIELD_NUMBER: _ClassVar[int]
    SHA256_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    N_AGENTS_FIELD_NUMBER: _ClassVar[int]
    ITEMS_FIELD_NUMBER: _ClassVar[int]
    OPTIONS_FIELD_NUMBER: _ClassVar[int]
    SUBTASKS_FIELD_NUMBER: _ClassVar[int]
    ZONES_FIELD_NUMBER: _ClassVar[int]
    DISPLAY_NAMES_FIELD_NUMBER: _ClassVar[int]
    EPISODE_LENGTH_FIELD_NUMBER: _ClassVar[int]
    header: Header
    name: str
    source_yaml: str
    sha256: str
    width: int
    height: int
    n_agents: int
    items: _containers.RepeatedScalarFieldContainer[str]
    options: _containers.RepeatedScalarFieldContainer[str]
    subtasks: _containers.RepeatedCompositeFieldContainer[SubtaskSpec]
    zones: _containers.RepeatedCompositeFieldContainer[ZoneSpec]
    display_names: _containers.ScalarMap[str, str]
    episode_length: int
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., name: _Optional[str] = ..., source_yaml: _Optional[str] = ..., sha256: _Optional[str] = ..., width: _Optional[int] = ..., height: _Optional[int] = ..., n_agents: _Optional[int] = ..., items: _Optional[_Iterable[str]] = ..., options: _Optional[_Iterable[str]] = ..., subtasks: _Optional[_Iterable[_Union[SubtaskSpec, _Mapping]]] = ..., zones: _Optional[_Iterable[_Union[ZoneSpec, _Mapping]]] = ..., display_names: _Optional[_Mapping[str, str]] = ..., episode_length: _Optional[int] = ...) -> None: ...

class InventoryReport(_message.Message):
    __slots__ = ("header", "env_step", "policy_version", "worker", "n_agents", "n_items", "env_ids", "request_ids", "inventory", "options", "option_age", "triggers", "stale_steps")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    ENV_STEP_FIELD_NUMBER: _ClassVar[int]
    POLICY_VERSION_FIELD_NUMBER: _ClassVar[int]
    WORKER_FIELD_NUMBER: _ClassVar[int]
    N_AGENTS_FIELD_NUMBER: _ClassVar[int]
    N_ITEMS_FIELD_NUMBER: _ClassVar[int]
    ENV_IDS_FIELD_NUMBER: _ClassVar[int]
    REQUEST_IDS_FIELD_NUMBER: _ClassVar[int]
    INVENTORY_FIELD_NUMBER: _ClassVar[int]
    OPTIONS_FIELD_NUMBER: _ClassVar[int]
    OPTION_AGE_FIELD_NUMBER: _ClassVar[int]
    TRIGGERS_FIELD_NUMBER: _ClassVar[int]
    STALE_STEPS_FIELD_NUMBER: _ClassVar[int]
    header: Header
    env_step: int
    policy_version: int
    worker: int
    n_agents: int
    n_items: int
    env_ids: _containers.RepeatedScalarFieldContainer[int]
    request_ids: _containers.RepeatedScalarFieldContainer[int]
    inventory: _containers.RepeatedScalarFieldContainer[int]
    options: _containers.RepeatedScalarFieldContainer[int]
    option_age: _containers.RepeatedScalarFieldContainer[int]
    triggers: _containers.RepeatedScalarFieldContainer[Trigger]
    stale_steps: int
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., env_step: _Optional[int] = ..., policy_version: _Optional[int] = ..., worker: _Optional[int] = ..., n_agents: _Optional[int] = ..., n_items: _Optional[int] = ..., env_ids: _Optional[_Iterable[int]] = ..., request_ids: _Optional[_Iterable[int]] = ..., inventory: _Optional[_Iterable[int]] = ..., options: _Optional[_Iterable[int]] = ..., option_age: _Optional[_Iterable[int]] = ..., triggers: _Optional[_Iterable[_Union[Trigger, str]]] = ..., stale_steps: _Optional[int] = ...) -> None: ...

class OptionAssignment(_message.Message):
    __slots__ = ("header", "request_ids", "env_ids", "n_agents", "options", "sources", "reasoning", "latency_s")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    REQUEST_IDS_FIELD_NUMBER: _ClassVar[int]
    ENV_IDS_FIELD_NUMBER: _ClassVar[int]
    N_AGENTS_FIELD_NUMBER: _ClassVar[int]
    OPTIONS_FIELD_NUMBER: _ClassVar[int]
    SOURCES_FIELD_NUMBER: _ClassVar[int]
    REASONING_FIELD_NUMBER: _ClassVar[int]
    LATENCY_S_FIELD_NUMBER: _ClassVar[int]
    header: Header
    request_ids: _containers.RepeatedScalarFieldContainer[int]
    env_ids: _containers.RepeatedScalarFieldContainer[int]
    n_agents: int
    options: _containers.RepeatedScalarFieldContainer[int]
    sources: _containers.RepeatedScalarFieldContainer[Source]
    reasoning: str
    latency_s: float
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., request_ids: _Optional[_Iterable[int]] = ..., env_ids: _Optional[_Iterable[int]] = ..., n_agents: _Optional[int] = ..., options: _Optional[_Iterable[int]] = ..., sources: _Optional[_Iterable[_Union[Source, str]]] = ..., reasoning: _Optional[str] = ..., latency_s: _Optional[float] = ...) -> None: ...

class WeightVector(_message.Message):
    __slots__ = ("header", "intervention_id", "update", "subtasks", "raw_logits", "softmax_weights", "ema_weights", "reasoning", "trigger", "rolled_back", "budget_k", "shaping_lambda")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    INTERVENTION_ID_FIELD_NUMBER: _ClassVar[int]
    UPDATE_FIELD_NUMBER: _ClassVar[int]
    SUBTASKS_FIELD_NUMBER: _ClassVar[int]
    RAW_LOGITS_FIELD_NUMBER: _ClassVar[int]
    SOFTMAX_WEIGHTS_FIELD_NUMBER: _ClassVar[int]
    EMA_WEIGHTS_FIELD_NUMBER: _ClassVar[int]
    REASONING_FIELD_NUMBER: _ClassVar[int]
    TRIGGER_FIELD_NUMBER: _ClassVar[int]
    ROLLED_BACK_FIELD_NUMBER: _ClassVar[int]
    BUDGET_K_FIELD_NUMBER: _ClassVar[int]
    SHAPING_LAMBDA_FIELD_NUMBER: _ClassVar[int]
    header: Header
    intervention_id: int
    update: int
    subtasks: _containers.RepeatedScalarFieldContainer[str]
    raw_logits: _containers.RepeatedScalarFieldContainer[float]
    softmax_weights: _containers.RepeatedScalarFieldContainer[float]
    ema_weights: _containers.RepeatedScalarFieldContainer[float]
    reasoning: str
    trigger: str
    rolled_back: bool
    budget_k: int
    shaping_lambda: float
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., intervention_id: _Optional[int] = ..., update: _Optional[int] = ..., subtasks: _Optional[_Iterable[str]] = ..., raw_logits: _Optional[_Iterable[float]] = ..., softmax_weights: _Optional[_Iterable[float]] = ..., ema_weights: _Optional[_Iterable[float]] = ..., reasoning: _Optional[str] = ..., trigger: _Optional[str] = ..., rolled_back: _Optional[bool] = ..., budget_k: _Optional[int] = ..., shaping_lambda: _Optional[float] = ...) -> None: ...

class TrainingStats(_message.Message):
    __slots__ = ("header", "update", "env_steps", "policy_version", "subtasks", "completion_rates", "goal_success_rate", "td_error_mean", "td_error_var", "approx_kl_max", "approx_kl_mean", "early_stop", "kl_early_stops_total", "policy_loss", "value_loss", "entropy", "explained_variance", "clipfrac", "env_steps_per_s", "update_seconds", "wall_s", "episodes", "mean_episode_return", "policy_lag", "mean_env_reward", "commander_queries", "staleness_resets", "rollout_seconds")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    UPDATE_FIELD_NUMBER: _ClassVar[int]
    ENV_STEPS_FIELD_NUMBER: _ClassVar[int]
    POLICY_VERSION_FIELD_NUMBER: _ClassVar[int]
    SUBTASKS_FIELD_NUMBER: _ClassVar[int]
    COMPLETION_RATES_FIELD_NUMBER: _ClassVar[int]
    GOAL_SUCCESS_RATE_FIELD_NUMBER: _ClassVar[int]
    TD_ERROR_MEAN_FIELD_NUMBER: _ClassVar[int]
    TD_ERROR_VAR_FIELD_NUMBER: _ClassVar[int]
    APPROX_KL_MAX_FIELD_NUMBER: _ClassVar[int]
    APPROX_KL_MEAN_FIELD_NUMBER: _ClassVar[int]
    EARLY_STOP_FIELD_NUMBER: _ClassVar[int]
    KL_EARLY_STOPS_TOTAL_FIELD_NUMBER: _ClassVar[int]
    POLICY_LOSS_FIELD_NUMBER: _ClassVar[int]
    VALUE_LOSS_FIELD_NUMBER: _ClassVar[int]
    ENTROPY_FIELD_NUMBER: _ClassVar[int]
    EXPLAINED_VARIANCE_FIELD_NUMBER: _ClassVar[int]
    CLIPFRAC_FIELD_NUMBER: _ClassVar[int]
    ENV_STEPS_PER_S_FIELD_NUMBER: _ClassVar[int]
    UPDATE_SECONDS_FIELD_NUMBER: _ClassVar[int]
    WALL_S_FIELD_NUMBER: _ClassVar[int]
    EPISODES_FIELD_NUMBER: _ClassVar[int]
    MEAN_EPISODE_RETURN_FIELD_NUMBER: _ClassVar[int]
    POLICY_LAG_FIELD_NUMBER: _ClassVar[int]
    MEAN_ENV_REWARD_FIELD_NUMBER: _ClassVar[int]
    COMMANDER_QUERIES_FIELD_NUMBER: _ClassVar[int]
    STALENESS_RESETS_FIELD_NUMBER: _ClassVar[int]
    ROLLOUT_SECONDS_FIELD_NUMBER: _ClassVar[int]
    header: Header
    update: int
    env_steps: int
    policy_version: int
    subtasks: _containers.RepeatedScalarFieldContainer[str]
    completion_rates: _containers.RepeatedScalarFieldContainer[float]
    goal_success_rate: float
    td_error_mean: _containers.RepeatedScalarFieldContainer[float]
    td_error_var: _containers.RepeatedScalarFieldContainer[float]
    approx_kl_max: float
    approx_kl_mean: float
    early_stop: bool
    kl_early_stops_total: int
    policy_loss: float
    value_loss: float
    entropy: float
    explained_variance: float
    clipfrac: float
    env_steps_per_s: float
    update_seconds: float
    wall_s: float
    episodes: int
    mean_episode_return: float
    policy_lag: float
    mean_env_reward: float
    commander_queries: int
    staleness_resets: int
    rollout_seconds: float
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., update: _Optional[int] = ..., env_steps: _Optional[int] = ..., policy_version: _Optional[int] = ..., subtasks: _Optional[_Iterable[str]] = ..., completion_rates: _Optional[_Iterable[float]] = ..., goal_success_rate: _Optional[float] = ..., td_error_mean: _Optional[_Iterable[float]] = ..., td_error_var: _Optional[_Iterable[float]] = ..., approx_kl_max: _Optional[float] = ..., approx_kl_mean: _Optional[float] = ..., early_stop: _Optional[bool] = ..., kl_early_stops_total: _Optional[int] = ..., policy_loss: _Optional[float] = ..., value_loss: _Optional[float] = ..., entropy: _Optional[float] = ..., explained_variance: _Optional[float] = ..., clipfrac: _Optional[float] = ..., env_steps_per_s: _Optional[float] = ..., update_seconds: _Optional[float] = ..., wall_s: _Optional[float] = ..., episodes: _Optional[int] = ..., mean_episode_return: _Optional[float] = ..., policy_lag: _Optional[float] = ..., mean_env_reward: _Optional[float] = ..., commander_queries: _Optional[int] = ..., staleness_resets: _Optional[int] = ..., rollout_seconds: _Optional[float] = ...) -> None: ...

class PolicyWeights(_message.Message):
    __slots__ = ("header", "version", "tensors", "format", "incarnation", "waiting_for")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    TENSORS_FIELD_NUMBER: _ClassVar[int]
    FORMAT_FIELD_NUMBER: _ClassVar[int]
    INCARNATION_FIELD_NUMBER: _ClassVar[int]
    WAITING_FOR_FIELD_NUMBER: _ClassVar[int]
    header: Header
    version: int
    tensors: _containers.RepeatedCompositeFieldContainer[Array]
    format: str
    incarnation: int
    waiting_for: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., version: _Optional[int] = ..., tensors: _Optional[_Iterable[_Union[Array, _Mapping]]] = ..., format: _Optional[str] = ..., incarnation: _Optional[int] = ..., waiting_for: _Optional[_Iterable[int]] = ...) -> None: ...

class RolloutBatch(_message.Message):
    __slots__ = ("header", "worker", "policy_version", "num_envs", "num_steps", "env_offset", "arrays", "episodes", "commander_queries", "staleness_resets", "collect_seconds")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    WORKER_FIELD_NUMBER: _ClassVar[int]
    POLICY_VERSION_FIELD_NUMBER: _ClassVar[int]
    NUM_ENVS_FIELD_NUMBER: _ClassVar[int]
    NUM_STEPS_FIELD_NUMBER: _ClassVar[int]
    ENV_OFFSET_FIELD_NUMBER: _ClassVar[int]
    ARRAYS_FIELD_NUMBER: _ClassVar[int]
    EPISODES_FIELD_NUMBER: _ClassVar[int]
    COMMANDER_QUERIES_FIELD_NUMBER: _ClassVar[int]
    STALENESS_RESETS_FIELD_NUMBER: _ClassVar[int]
    COLLECT_SECONDS_FIELD_NUMBER: _ClassVar[int]
    header: Header
    worker: int
    policy_version: int
    num_envs: int
    num_steps: int
    env_offset: int
    arrays: _containers.RepeatedCompositeFieldContainer[Array]
    episodes: _containers.RepeatedCompositeFieldContainer[EpisodeSummary]
    commander_queries: int
    staleness_resets: int
    collect_seconds: float
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., worker: _Optional[int] = ..., policy_version: _Optional[int] = ..., num_envs: _Optional[int] = ..., num_steps: _Optional[int] = ..., env_offset: _Optional[int] = ..., arrays: _Optional[_Iterable[_Union[Array, _Mapping]]] = ..., episodes: _Optional[_Iterable[_Union[EpisodeSummary, _Mapping]]] = ..., commander_queries: _Optional[int] = ..., staleness_resets: _Optional[int] = ..., collect_seconds: _Optional[float] = ...) -> None: ...

class EpisodeSummary(_message.Message):
    __slots__ = ("header", "worker", "env_id", "episode_return", "length", "subtasks_reached", "terminated", "truncated", "game_over", "goal")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    WORKER_FIELD_NUMBER: _ClassVar[int]
    ENV_ID_FIELD_NUMBER: _ClassVar[int]
    EPISODE_RETURN_FIELD_NUMBER: _ClassVar[int]
    LENGTH_FIELD_NUMBER: _ClassVar[int]
    SUBTASKS_REACHED_FIELD_NUMBER: _ClassVar[int]
    TERMINATED_FIELD_NUMBER: _ClassVar[int]
    TRUNCATED_FIELD_NUMBER: _ClassVar[int]
    GAME_OVER_FIELD_NUMBER: _ClassVar[int]
    GOAL_FIELD_NUMBER: _ClassVar[int]
    header: Header
    worker: int
    env_id: int
    episode_return: float
    length: int
    subtasks_reached: _containers.RepeatedScalarFieldContainer[str]
    terminated: bool
    truncated: bool
    game_over: bool
    goal: int
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., worker: _Optional[int] = ..., env_id: _Optional[int] = ..., episode_return: _Optional[float] = ..., length: _Optional[int] = ..., subtasks_reached: _Optional[_Iterable[str]] = ..., terminated: _Optional[bool] = ..., truncated: _Optional[bool] = ..., game_over: _Optional[bool] = ..., goal: _Optional[int] = ...) -> None: ...

class Frame(_message.Message):
    __slots__ = ("header", "env_id", "step", "agent_x", "agent_y", "agent_hp", "enemy_x", "enemy_y", "enemy_hp", "enemy_alive", "inventory", "options", "reward", "done", "crossing_open")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    ENV_ID_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    AGENT_X_FIELD_NUMBER: _ClassVar[int]
    AGENT_Y_FIELD_NUMBER: _ClassVar[int]
    AGENT_HP_FIELD_NUMBER: _ClassVar[int]
    ENEMY_X_FIELD_NUMBER: _ClassVar[int]
    ENEMY_Y_FIELD_NUMBER: _ClassVar[int]
    ENEMY_HP_FIELD_NUMBER: _ClassVar[int]
    ENEMY_ALIVE_FIELD_NUMBER: _ClassVar[int]
    INVENTORY_FIELD_NUMBER: _ClassVar[int]
    OPTIONS_FIELD_NUMBER: _ClassVar[int]
    REWARD_FIELD_NUMBER: _ClassVar[int]
    DONE_FIELD_NUMBER: _ClassVar[int]
    CROSSING_OPEN_FIELD_NUMBER: _ClassVar[int]
    header: Header
    env_id: int
    step: int
    agent_x: _containers.RepeatedScalarFieldContainer[int]
    agent_y: _containers.RepeatedScalarFieldContainer[int]
    agent_hp: _containers.RepeatedScalarFieldContainer[int]
    enemy_x: _containers.RepeatedScalarFieldContainer[int]
    enemy_y: _containers.RepeatedScalarFieldContainer[int]
    enemy_hp: _containers.RepeatedScalarFieldContainer[int]
    enemy_alive: _containers.RepeatedScalarFieldContainer[bool]
    inventory: _containers.RepeatedScalarFieldContainer[int]
    options: _containers.RepeatedScalarFieldContainer[int]
    reward: float
    done: bool
    crossing_open: bool
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., env_id: _Optional[int] = ..., step: _Optional[int] = ..., agent_x: _Optional[_Iterable[int]] = ..., agent_y: _Optional[_Iterable[int]] = ..., agent_hp: _Optional[_Iterable[int]] = ..., enemy_x: _Optional[_Iterable[int]] = ..., enemy_y: _Optional[_Iterable[int]] = ..., enemy_hp: _Optional[_Iterable[int]] = ..., enemy_alive: _Optional[_Iterable[bool]] = ..., inventory: _Optional[_Iterable[int]] = ..., options: _Optional[_Iterable[int]] = ..., reward: _Optional[float] = ..., done: _Optional[bool] = ..., crossing_open: _Optional[bool] = ...) -> None: ...

class Heartbeat(_message.Message):
    __slots__ = ("header", "service", "pid", "uptime_s", "state", "queue_depth", "policy_version", "counters", "detail")
    class State(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        STATE_UNSPECIFIED: _ClassVar[Heartbeat.State]
        STATE_STARTING: _ClassVar[Heartbeat.State]
        STATE_RUNNING: _ClassVar[Heartbeat.State]
        STATE_STOPPING: _ClassVar[Heartbeat.State]
        STATE_DEGRADED: _ClassVar[Heartbeat.State]
    STATE_UNSPECIFIED: Heartbeat.State
    STATE_STARTING: Heartbeat.State
    STATE_RUNNING: Heartbeat.State
    STATE_STOPPING: Heartbeat.State
    STATE_DEGRADED: Heartbeat.State
    class CountersEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: int
        def __init__(self, key: _Optional[str] = ..., value: _Optional[int] = ...) -> None: ...
    HEADER_FIELD_NUMBER: _ClassVar[int]
    SERVICE_FIELD_NUMBER: _ClassVar[int]
    PID_FIELD_NUMBER: _ClassVar[int]
    UPTIME_S_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    QUEUE_DEPTH_FIELD_NUMBER: _ClassVar[int]
    POLICY_VERSION_FIELD_NUMBER: _ClassVar[int]
    COUNTERS_FIELD_NUMBER: _ClassVar[int]
    DETAIL_FIELD_NUMBER: _ClassVar[int]
    header: Header
    service: str
    pid: int
    uptime_s: float
    state: Heartbeat.State
    queue_depth: int
    policy_version: int
    counters: _containers.ScalarMap[str, int]
    detail: str
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., service: _Optional[str] = ..., pid: _Optional[int] = ..., uptime_s: _Optional[float] = ..., state: _Optional[_Union[Heartbeat.State, str]] = ..., queue_depth: _Optional[int] = ..., policy_version: _Optional[int] = ..., counters: _Optional[_Mapping[str, int]] = ..., detail: _Optional[str] = ...) -> None: ...

class CommanderQueryLog(_message.Message):
    __slots__ = ("header", "request_id", "kind", "backend", "model", "prompt", "raw_reply", "parsed_json", "latency_s", "cache_hit", "error", "attempt", "n_envs_served", "fallback", "reasoning", "repaired", "n_states", "raw_reply_bytes")
    class Kind(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        KIND_UNSPECIFIED: _ClassVar[CommanderQueryLog.Kind]
        KIND_ASSIGNMENT: _ClassVar[CommanderQueryLog.Kind]
        KIND_REFLECTION: _ClassVar[CommanderQueryLog.Kind]
        KIND_WEIGHTS: _ClassVar[CommanderQueryLog.Kind]
        KIND_REPAIR: _ClassVar[CommanderQueryLog.Kind]
    KIND_UNSPECIFIED: CommanderQueryLog.Kind
    KIND_ASSIGNMENT: CommanderQueryLog.Kind
    KIND_REFLECTION: CommanderQueryLog.Kind
    KIND_WEIGHTS: CommanderQueryLog.Kind
    KIND_REPAIR: CommanderQueryLog.Kind
    HEADER_FIELD_NUMBER: _ClassVar[int]
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    KIND_FIELD_NUMBER: _ClassVar[int]
    BACKEND_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    PROMPT_FIELD_NUMBER: _ClassVar[int]
    RAW_REPLY_FIELD_NUMBER: _ClassVar[int]
    PARSED_JSON_FIELD_NUMBER: _ClassVar[int]
    LATENCY_S_FIELD_NUMBER: _ClassVar[int]
    CACHE_HIT_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    ATTEMPT_FIELD_NUMBER: _ClassVar[int]
    N_ENVS_SERVED_FIELD_NUMBER: _ClassVar[int]
    FALLBACK_FIELD_NUMBER: _ClassVar[int]
    REASONING_FIELD_NUMBER: _ClassVar[int]
    REPAIRED_FIELD_NUMBER: _ClassVar[int]
    N_STATES_FIELD_NUMBER: _ClassVar[int]
    RAW_REPLY_BYTES_FIELD_NUMBER: _ClassVar[int]
    header: Header
    request_id: int
    kind: CommanderQueryLog.Kind
    backend: str
    model: str
    prompt: str
    raw_reply: str
    parsed_json: str
    latency_s: float
    cache_hit: bool
    error: str
    attempt: int
    n_envs_served: int
    fallback: bool
    reasoning: str
    repaired: bool
    n_states: int
    raw_reply_bytes: bytes
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., request_id: _Optional[int] = ..., kind: _Optional[_Union[CommanderQueryLog.Kind, str]] = ..., backend: _Optional[str] = ..., model: _Optional[str] = ..., prompt: _Optional[str] = ..., raw_reply: _Optional[str] = ..., parsed_json: _Optional[str] = ..., latency_s: _Optional[float] = ..., cache_hit: _Optional[bool] = ..., error: _Optional[str] = ..., attempt: _Optional[int] = ..., n_envs_served: _Optional[int] = ..., fallback: _Optional[bool] = ..., reasoning: _Optional[str] = ..., repaired: _Optional[bool] = ..., n_states: _Optional[int] = ..., raw_reply_bytes: _Optional[bytes] = ...) -> None: ...

class Control(_message.Message):
    __slots__ = ("header", "command", "token", "aliases", "at_update", "reason", "target")
    class Command(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        COMMAND_UNSPECIFIED: _ClassVar[Control.Command]
        COMMAND_PAUSE: _ClassVar[Control.Command]
        COMMAND_RESUME: _ClassVar[Control.Command]
        COMMAND_STOP: _ClassVar[Control.Command]
        COMMAND_ALIAS: _ClassVar[Control.Command]
        COMMAND_CHECKPOINT: _ClassVar[Control.Command]
    COMMAND_UNSPECIFIED: Control.Command
    COMMAND_PAUSE: Control.Command
    COMMAND_RESUME: Control.Command
    COMMAND_STOP: Control.Command
    COMMAND_ALIAS: Control.Command
    COMMAND_CHECKPOINT: Control.Command
    class AliasesEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: str
        def __init__(self, key: _Optional[str] = ..., value: _Optional[str] = ...) -> None: ...
    HEADER_FIELD_NUMBER: _ClassVar[int]
    COMMAND_FIELD_NUMBER: _ClassVar[int]
    TOKEN_FIELD_NUMBER: _ClassVar[int]
    ALIASES_FIELD_NUMBER: _ClassVar[int]
    AT_UPDATE_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    TARGET_FIELD_NUMBER: _ClassVar[int]
    header: Header
    command: Control.Command
    token: str
    aliases: _containers.ScalarMap[str, str]
    at_update: int
    reason: str
    target: str
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., command: _Optional[_Union[Control.Command, str]] = ..., token: _Optional[str] = ..., aliases: _Optional[_Mapping[str, str]] = ..., at_update: _Optional[int] = ..., reason: _Optional[str] = ..., target: _Optional[str] = ...) -> None: ...
