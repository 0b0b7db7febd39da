from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from typing import ClassVar as _ClassVar, Iterable as _Iterable, Mapping as _Mapping, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Array(_message.Message):
    __slots__ = ("dtype", "shape", "data")
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    dtype: str
    shape: _containers.RepeatedScalarFieldContainer[int]
    data: bytes
    def __init__(self, dtype: _Optional[str] = ..., shape: _Optional[_Iterable[int]] = ..., data: _Optional[bytes] = ...) -> None: ...

class Physics(_message.Message):
    __slots__ = ("nq", "nv", "nmocap", "nbody", "nsite", "f64", "qpos", "qvel", "mocap_pos", "mocap_quat", "body_pos", "site_pos")
    NQ_FIELD_NUMBER: _ClassVar[int]
    NV_FIELD_NUMBER: _ClassVar[int]
    NMOCAP_FIELD_NUMBER: _ClassVar[int]
    NBODY_FIELD_NUMBER: _ClassVar[int]
    NSITE_FIELD_NUMBER: _ClassVar[int]
    F64_FIELD_NUMBER: _ClassVar[int]
    QPOS_FIELD_NUMBER: _ClassVar[int]
    QVEL_FIELD_NUMBER: _ClassVar[int]
    MOCAP_POS_FIELD_NUMBER: _ClassVar[int]
    MOCAP_QUAT_FIELD_NUMBER: _ClassVar[int]
    BODY_POS_FIELD_NUMBER: _ClassVar[int]
    SITE_POS_FIELD_NUMBER: _ClassVar[int]
    nq: int
    nv: int
    nmocap: int
    nbody: int
    nsite: int
    f64: bytes
    qpos: Array
    qvel: Array
    mocap_pos: Array
    mocap_quat: Array
    body_pos: Array
    site_pos: Array
    def __init__(self, nq: _Optional[int] = ..., nv: _Optional[int] = ..., nmocap: _Optional[int] = ..., nbody: _Optional[int] = ..., nsite: _Optional[int] = ..., f64: _Optional[bytes] = ..., qpos: _Optional[_Union[Array, _Mapping]] = ..., qvel: _Optional[_Union[Array, _Mapping]] = ..., mocap_pos: _Optional[_Union[Array, _Mapping]] = ..., mocap_quat: _Optional[_Union[Array, _Mapping]] = ..., body_pos: _Optional[_Union[Array, _Mapping]] = ..., site_pos: _Optional[_Union[Array, _Mapping]] = ...) -> None: ...

class Steps(_message.Message):
    __slots__ = ("length", "obs_dim", "act_dim", "f32", "flags")
    LENGTH_FIELD_NUMBER: _ClassVar[int]
    OBS_DIM_FIELD_NUMBER: _ClassVar[int]
    ACT_DIM_FIELD_NUMBER: _ClassVar[int]
    F32_FIELD_NUMBER: _ClassVar[int]
    FLAGS_FIELD_NUMBER: _ClassVar[int]
    length: int
    obs_dim: int
    act_dim: int
    f32: bytes
    flags: bytes
    def __init__(self, length: _Optional[int] = ..., obs_dim: _Optional[int] = ..., act_dim: _Optional[int] = ..., f32: _Optional[bytes] = ..., flags: _Optional[bytes] = ...) -> None: ...

class Segment(_message.Message):
    __slots__ = ("run", "actor", "episode", "t0", "policy_version", "task", "steps", "physics", "obs", "actions", "rewards", "successes", "terminals", "episode_end", "seq")
    RUN_FIELD_NUMBER: _ClassVar[int]
    ACTOR_FIELD_NUMBER: _ClassVar[int]
    EPISODE_FIELD_NUMBER: _ClassVar[int]
    T0_FIELD_NUMBER: _ClassVar[int]
    POLICY_VERSION_FIELD_NUMBER: _ClassVar[int]
    TASK_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    PHYSICS_FIELD_NUMBER: _ClassVar[int]
    OBS_FIELD_NUMBER: _ClassVar[int]
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    REWARDS_FIELD_NUMBER: _ClassVar[int]
    SUCCESSES_FIELD_NUMBER: _ClassVar[int]
    TERMINALS_FIELD_NUMBER: _ClassVar[int]
    EPISODE_END_FIELD_NUMBER: _ClassVar[int]
    SEQ_FIELD_NUMBER: _ClassVar[int]
    run: str
    actor: str
    episode: int
    t0: int
    policy_version: int
    task: str
    steps: Steps
    physics: Physics
    obs: Array
    actions: Array
    rewards: Array
    successes: Array
    terminals: Array
    episode_end: bool
    seq: int
    def __init__(self, run: _Optional[str] = ..., actor: _Optional[str] = ..., episode: _Optional[int] = ..., t0: _Optional[int] = ..., policy_version: _Optional[int] = ..., task: _Optional[str] = ..., steps: _Optional[_Union[Steps, _Mapping]] = ..., physics: _Optional[_Union[Physics, _Mapping]] = ..., obs: _Optional[_Union[Array, _Mapping]] = ..., actions: _Optional[_Union[Array, _Mapping]] = ..., rewards: _Optional[_Union[Array, _Mapping]] = ..., successes: _Optional[_Union[Array, _Mapping]] = ..., terminals: _Optional[_Union[Array, _Mapping]] = ..., episode_end: bool = ..., seq: _Optional[int] = ...) -> None: ...

class PolicySnapshot(_message.Message):
    __slots__ = ("run", "version", "env_steps", "weights", "task", "incarnation", "eval_weights")
    RUN_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    ENV_STEPS_FIELD_NUMBER: _ClassVar[int]
    WEIGHTS_FIELD_NUMBER: _ClassVar[int]
    TASK_FIELD_NUMBER: _ClassVar[int]
    INCARNATION_FIELD_NUMBER: _ClassVar[int]
    EVAL_WEIGHTS_FIELD_NUMBER: _ClassVar[int]
    run: str
    version: int
    env_steps: int
    weights: bytes
    task: str
    incarnation: int
    eval_weights: bytes
    def __init__(self, run: _Optional[str] = ..., version: _Optional[int] = ..., env_steps: _Optional[int] = ..., weights: _Optional[bytes] = ..., task: _Optional[str] = ..., incarnation: _Optional[int] = ..., eval_weights: _Optional[bytes] = ...) -> None: ...

class Control(_message.Message):
    __slots__ = ("run", "granted_steps", "stop", "learner_env_steps", "received_steps", "incarnation")
    class GrantedStepsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: int
        def __init__(self, key: _Optional[str] = ..., value: _Optional[int] = ...) -> None: ...
    class ReceivedStepsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: int
        def __init__(self, key: _Optional[str] = ..., value: _Optional[int] = ...) -> None: ...
    RUN_FIELD_NUMBER: _ClassVar[int]
    GRANTED_STEPS_FIELD_NUMBER: _ClassVar[int]
    STOP_FIELD_NUMBER: _ClassVar[int]
    LEARNER_ENV_STEPS_FIELD_NUMBER: _ClassVar[int]
    RECEIVED_STEPS_FIELD_NUMBER: _ClassVar[int]
    INCARNATION_FIELD_NUMBER: _ClassVar[int]
    run: str
    granted_steps: _containers.ScalarMap[str, int]
    stop: bool
    learner_env_steps: int
    received_steps: _containers.ScalarMap[str, int]
    incarnation: int
    def __init__(self, run: _Optional[str] = ..., granted_steps: _Optional[_Mapping[str, int]] = ..., stop: bool = ..., learner_env_steps: _Optional[int] = ..., received_steps: _Optional[_Mapping[str, int]] = ..., incarnation: _Optional[int] = ...) -> None: ...

class PreferenceQuery(_message.Message):
    __slots__ = ("run", "id", "task", "seg0", "seg1", "round", "created")
    RUN_FIELD_NUMBER: _ClassVar[int]
    ID_FIELD_NUMBER: _ClassVar[int]
    TASK_FIELD_NUMBER: _ClassVar[int]
    SEG0_FIELD_NUMBER: _ClassVar[int]
    SEG1_FIELD_NUMBER: _ClassVar[int]
    ROUND_FIELD_NUMBER: _ClassVar[int]
    CREATED_FIELD_NUMBER: _ClassVar[int]
    run: str
    id: int
    task: str
    seg0: Segment
    seg1: Segment
    round: int
    created: float
    def __init__(self, run: _Optional[str] = ..., id: _Optional[int] = ..., task: _Optional[str] = ..., seg0: _Optional[_Union[Segment, _Mapping]] = ..., seg1: _Optional[_Union[Segment, _Mapping]] = ..., round: _Optional[int] = ..., created: _Optional[float] = ...) -> None: ...

class PreferenceLabel(_message.Message):
    __slots__ = ("run", "query_id", "choice", "source", "annotator", "raw", "seq", "created")
    class Choice(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        CHOICE_UNSPECIFIED: _ClassVar[PreferenceLabel.Choice]
        FIRST: _ClassVar[PreferenceLabel.Choice]
        SECOND: _ClassVar[PreferenceLabel.Choice]
        EQUAL: _ClassVar[PreferenceLabel.Choice]
        NO_PREFERENCE: _ClassVar[PreferenceLabel.Choice]
    CHOICE_UNSPECIFIED: PreferenceLabel.Choice
    FIRST: PreferenceLabel.Choice
    SECOND: PreferenceLabel.Choice
    EQUAL: PreferenceLabel.Choice
    NO_PREFERENCE: PreferenceLabel.Choice
    RUN_FIELD_NUMBER: _ClassVar[int]
    QUERY_ID_FIELD_NUMBER: _ClassVar[int]
    CHOICE_FIELD_NUMBER: _ClassVar[int]
    SOURCE_FIELD_NUMBER: _ClassVar[int]
    ANNOTATOR_FIELD_NUMBER: _ClassVar[int]
    RAW_FIELD_NUMBER: _ClassVar[int]
    SEQ_FIELD_NUMBER: _ClassVar[int]
    CREATED_FIELD_NUMBER: _ClassVar[int]
    run: str
    query_id: int
    choice: PreferenceLabel.Choice
    source: str
    annotator: str
    raw: str
    seq: int
    created: float
    def __init__(self, run: _Optional[str] = ..., query_id: _Optional[int] = ..., choice: _Optional[_Union[PreferenceLabel.Choice, str]] = ..., source: _Optional[str] = ..., annotator: _Optional[str] = ..., raw: _Optional[str] = ..., seq: _Optional[int] = ..., created: _Optional[float] = ...) -> None: ...

class LabelRecord(_message.Message):
    __slots__ = ("label", "query")
    LABEL_FIELD_NUMBER: _ClassVar[int]
    QUERY_FIELD_NUMBER: _ClassVar[int]
    label: PreferenceLabel
    query: PreferenceQuery
    def __init__(self, label: _Optional[_Union[PreferenceLabel, _Mapping]] = ..., query: _Optional[_Union[PreferenceQuery, _Mapping]] = ...) -> None: ...

class EvalReport(_message.Message):
    __slots__ = ("run", "actor", "policy_version", "policy_env_steps", "episode_return", "success", "episode_length")
    RUN_FIELD_NUMBER: _ClassVar[int]
    ACTOR_FIELD_NUMBER: _ClassVar[int]
    POLICY_VERSION_FIELD_NUMBER: _ClassVar[int]
    POLICY_ENV_STEPS_FIELD_NUMBER: _ClassVar[int]
    EPISODE_RETURN_FIELD_NUMBER: _ClassVar[int]
    SUCCESS_FIELD_NUMBER: _ClassVar[int]
    EPISODE_LENGTH_FIELD_NUMBER: _ClassVar[int]
    run: str
    actor: str
    policy_version: int
    policy_env_steps: int
    episode_return: float
    success: bool
    episode_length: int
    def __init__(self, run: _Optional[str] = ..., actor: _Optional[str] = ..., policy_version: _Optional[int] = ..., policy_env_steps: _Optional[int] = ..., episode_return: _Optional[float] = ..., success: bool = ..., episode_length: _Optional[int] = ...) -> None: ...
