"""One MCAP file per episode: the names callers import, from the schemas, the writer and the reader beside it."""

from __future__ import annotations

from fame.data.episode_reader import Episode, episode_paths, read_episode, read_episodes
from fame.data.episode_schema import (
    ACTION_TOPIC,
    CHUNK_TOPIC,
    GATE_TOPIC,
    IMAGE_TOPIC,
    JOINTS_TOPIC,
    META_NAME,
    PROPRIO_TOPIC,
    STATE_TOPIC,
    TCP_FRAME,
    TCP_TOPIC,
    EpisodeMeta,
)
from fame.data.episode_writer import COMPRESSION, DEFAULT_CHUNK_SIZE, EpisodeWriter
from fame.data.frames import decode_jpeg

__all__ = [
    "ACTION_TOPIC",
    "CHUNK_TOPIC",
    "COMPRESSION",
    "DEFAULT_CHUNK_SIZE",
    "GATE_TOPIC",
    "IMAGE_TOPIC",
    "JOINTS_TOPIC",
    "META_NAME",
    "PROPRIO_TOPIC",
    "STATE_TOPIC",
    "TCP_FRAME",
    "TCP_TOPIC",
    "Episode",
    "EpisodeMeta",
    "EpisodeWriter",
    "decode_jpeg",
    "episode_paths",
    "read_episode",
    "read_episodes",
]
