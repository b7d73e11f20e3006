"""Runs on disk: one MCAP file per run (see the README's "Files" section).

The :class:`Run` type is defined here because it is what logs hold; the MCAP
writer/reader and foreign-log import live here too.

Layout of a run file (defaults in ``precomp/logs.toml``, :class:`LogSettings`):

- metadata record ``run``: grid (``t0_s``, ``rate_hz``, ``axes``, ``n_samples``), precomp version,
  ``meta_json`` / ``reference_meta_json`` (exact), and a readable copy ``meta.<key>`` of each
  entry of ``Run.meta`` (machine preset, preset hash, seed, ...);
- attachment: ``Run.source`` (e.g. the part's SVG), if any;
- channel ``/samples`` (protobuf ``precomp.SampleBlock``, schema registered as a
  ``FileDescriptorSet``): blocks of consecutive samples at full rate, each with its first sample
  index, start time and sample period, per axis the reference and measured position (m) as packed
  doubles, and the setpoint limiter flag per sample;
- channel ``/preview`` (JSON with a JSON Schema): one message per sample, decimated to at most
  ``max_rate_hz``, with ``ref_<axis>_m``, ``meas_<axis>_m``, ``error_<axis>_um`` (measured minus
  reference) and ``limiter``, for plotting in Foxglove.

Message log times are the sample times in ns (shifted so that the first is ≥ 0).
"""

from __future__ import annotations

import functools
import json
import math
import mimetypes
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from precomp import __version__, _config
from precomp._files import atomic_write
from precomp.errors import PrecompError
from precomp.trajectory import MAX_NPZ_BYTES, Trajectory, read_csv_columns, uniform_rate

CONFIG_PATH = Path(__file__).with_name("logs.toml")
FORMAT = "precomp-run/1"
SAMPLES_TOPIC = "/samples"
PREVIEW_TOPIC = "/preview"
SAMPLES_SCHEMA = "precomp.SampleBlock"
PREVIEW_SCHEMA = "precomp.Preview"
MCAP_MAGIC = b"\x89MCAP0\r\n"


@dataclass
class Run:
    """A reference and the position measured while the machine followed it, on one time grid.

    ``reference`` holds the commanded setpoints (N × axes, m) and the grid;
    ``measured`` is N × axes, m, sampled at the reference's sample times;
    ``limiter`` is N booleans, True where the machine's setpoint limiter was active;
    ``meta`` holds provenance (machine preset name and hash, seed, precomp version, ...);
    ``source`` is an optional attachment (file name, bytes), e.g. the SVG of the part.
    """

    reference: Trajectory
    measured: np.ndarray
    limiter: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)
    source: tuple[str, bytes] | None = None

    def __post_init__(self) -> None:
        self.measured = np.asarray(self.measured, dtype=float).reshape(self.reference.r.shape)
        self.limiter = np.asarray(self.limiter, dtype=bool).reshape(self.reference.n)

    @property
    def output(self) -> Trajectory:
        """The measured positions as a trajectory on the same grid."""
        return Trajectory(self.measured, self.reference.rate_hz, self.reference.t0_s, self.reference.axes)


# --------------------------------------------------------------------------- configuration and schemas


COMPRESSIONS = ("zstd", "lz4", "none")


@dataclass(frozen=True)
class McapSettings:
    """``logs.toml [mcap]``: samples per /samples block, chunk size (bytes) and compression of a run file."""

    block_samples: int
    chunk_size_bytes: int
    compression: str


@dataclass(frozen=True)
class PreviewSettings:
    """``logs.toml [preview]``: the highest rate (Hz) of the /preview channel."""

    max_rate_hz: float


INTERPOLATIONS = ("linear", "cubic")


@dataclass(frozen=True)
class PlanImportSettings:
    """``logs.toml [plan_import]``: how ``precomp import --plan`` checks and resamples a log of a plan entry.

    ``reference_match_um``: the most (µm) the logged reference may differ from the planned one once aligned (plus
    one count with ``--units counts:R``); ``max_gap_periods``: the longest step between log samples, in reference
    sample periods; ``measured_interpolation``: ``"linear"`` or ``"cubic"`` resampling of the measured position.
    """

    reference_match_um: float
    max_gap_periods: float
    measured_interpolation: str


@dataclass(frozen=True)
class LogSettings:
    """All of ``logs.toml``: the defaults of :func:`write_run` and of importing logs against a plan."""

    mcap: McapSettings
    preview: PreviewSettings
    plan_import: PlanImportSettings

    @classmethod
    def load(cls, path: str | Path = CONFIG_PATH) -> LogSettings:
        """The settings of ``path`` (default: the package's ``logs.toml``), validated."""
        return _config.load(cls, path)

    def validate(self) -> None:
        """Refuse values that cannot work, in one line."""
        if self.mcap.compression not in COMPRESSIONS:
            raise PrecompError(
                f"logs.toml: unknown compression {self.mcap.compression!r} (use {', '.join(COMPRESSIONS)})"
            )
        if self.mcap.block_samples < 1 or self.mcap.chunk_size_bytes < 1 or not self.preview.max_rate_hz > 0:
            raise PrecompError("logs.toml: block_samples, chunk_size_bytes and max_rate_hz must be positive")
        imp = self.plan_import
        if not (imp.reference_match_um >= 0 and imp.max_gap_periods > 0):
            raise PrecompError("logs.toml: [plan_import] needs reference_match_um >= 0 and max_gap_periods > 0")
        if imp.measured_interpolation not in INTERPOLATIONS:
            raise PrecompError(
                f"logs.toml: unknown measured_interpolation {imp.measured_interpolation!r} "
                f"(use {', '.join(INTERPOLATIONS)})"
            )


@functools.cache
def log_config() -> LogSettings:
    """The log defaults from ``precomp/logs.toml`` (read once)."""
    return LogSettings.load()


@functools.cache
def _samples_descriptor() -> tuple[type, bytes]:
    """The ``SampleBlock`` protobuf class (built at runtime, no protoc) and its FileDescriptorSet bytes."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    fdp = descriptor_pb2.FieldDescriptorProto
    opt, rep = fdp.LABEL_OPTIONAL, fdp.LABEL_REPEATED
    file = descriptor_pb2.FileDescriptorProto(name="precomp/sample_block.proto", package="precomp", syntax="proto3")
    axis = file.message_type.add(name="AxisBlock")
    axis.field.add(name="name", number=1, type=fdp.TYPE_STRING, label=opt)
    axis.field.add(name="reference_m", number=2, type=fdp.TYPE_DOUBLE, label=rep)
    axis.field.add(name="measured_m", number=3, type=fdp.TYPE_DOUBLE, label=rep)
    block = file.message_type.add(name="SampleBlock")
    block.field.add(name="first_sample", number=1, type=fdp.TYPE_UINT64, label=opt)
    block.field.add(name="start_time_s", number=2, type=fdp.TYPE_DOUBLE, label=opt)
    block.field.add(name="sample_period_s", number=3, type=fdp.TYPE_DOUBLE, label=opt)
    block.field.add(name="axes", number=4, type=fdp.TYPE_MESSAGE, type_name=".precomp.AxisBlock", label=rep)
    block.field.add(name="limiter", number=5, type=fdp.TYPE_BOOL, label=rep)
    pool = descriptor_pool.DescriptorPool()
    pool.Add(file)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(SAMPLES_SCHEMA))
    fds = descriptor_pb2.FileDescriptorSet(file=[file]).SerializeToString()
    return cls, fds


def preview_schema(axes: tuple[str, ...]) -> dict[str, Any]:
    """The JSON Schema of one ``/preview`` message for these axes."""
    props: dict[str, Any] = {"t_s": {"type": "number", "description": "sample time, s"}}
    for a in axes:
        props[f"ref_{a}_m"] = {"type": "number", "description": f"reference {a}, m"}
        props[f"meas_{a}_m"] = {"type": "number", "description": f"measured {a}, m"}
        props[f"error_{a}_um"] = {"type": "number", "description": f"measured minus reference {a}, µm"}
    props["limiter"] = {"type": "boolean", "description": "machine setpoint limiter active"}
    return {
        "title": PREVIEW_SCHEMA,
        "type": "object",
        "properties": props,
        "required": list(props),
        "additionalProperties": False,
    }


# --------------------------------------------------------------------------- writing


def _check_run(run: Run) -> None:
    """Refuse runs that cannot be logged exactly (non-finite values)."""
    bad = ~np.isfinite(run.measured)
    if bad.any():
        k, a = np.argwhere(bad)[0]
        raise PrecompError(f"run: non-finite measured position on axis {run.reference.axes[a]} at sample {k}")


def _json_meta(meta: dict[str, Any], what: str) -> str:
    try:
        return json.dumps(meta, sort_keys=True, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise PrecompError(f"run: {what} is not JSON-serialisable ({exc})") from None


def _metadata_record(run: Run) -> dict[str, str]:
    """The ``run`` metadata: exact grid and meta (JSON) plus a readable copy of each meta entry."""
    ref = run.reference
    record = {
        "format": FORMAT,
        "precomp_version": __version__,
        "axes": json.dumps(list(ref.axes)),
        "n_samples": str(ref.n),
        "rate_hz": repr(float(ref.rate_hz)),
        "t0_s": repr(float(ref.t0_s)),
        "meta_json": _json_meta(run.meta, "run meta"),
        "reference_meta_json": _json_meta(ref.meta, "reference meta"),
    }
    for key, value in run.meta.items():
        record[f"meta.{key}"] = value if isinstance(value, str) else json.dumps(value, sort_keys=True)
    return record


def _compression(name: str) -> Any:
    from mcap.writer import CompressionType

    return {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[name]


def write_run(
    run: Run,
    path: str | Path,
    *,
    preview_max_rate_hz: float | None = None,
    block_samples: int | None = None,
    chunk_size_bytes: int | None = None,
) -> Path:
    """Write ``run`` as one MCAP file at ``path`` (temporary name, then renamed); returns the path.

    Keyword arguments override the defaults of ``precomp/logs.toml``: the preview's highest rate
    (Hz), samples per protobuf block and the chunk size (bytes).
    """
    from mcap.writer import Writer

    _check_run(run)
    cfg = log_config()
    block = int(block_samples or cfg.mcap.block_samples)
    chunk = int(chunk_size_bytes or cfg.mcap.chunk_size_bytes)
    max_rate = float(preview_max_rate_hz or cfg.preview.max_rate_hz)
    record = _metadata_record(run)
    path = Path(path)
    with atomic_write(path, "wb") as fh:
        writer = Writer(fh, chunk_size=chunk, compression=_compression(cfg.mcap.compression), enable_data_crcs=True)
        writer.start(profile="", library="precomp")
        # Metadata and source come first, so that a truncated file still carries them.
        writer.add_metadata("run", record)
        if run.source is not None:
            name, data = run.source
            media = mimetypes.guess_type(name)[0] or "application/octet-stream"
            writer.add_attachment(create_time=0, log_time=0, name=name, media_type=media, data=bytes(data))
        cls, fds = _samples_descriptor()
        sid = writer.register_schema(SAMPLES_SCHEMA, "protobuf", fds)
        samples_ch = writer.register_channel(SAMPLES_TOPIC, "protobuf", sid)
        pid = writer.register_schema(
            PREVIEW_SCHEMA, "jsonschema", json.dumps(preview_schema(run.reference.axes)).encode()
        )
        preview_ch = writer.register_channel(PREVIEW_TOPIC, "json", pid)
        log_ns = _log_times_ns(run.reference)
        _write_samples(writer, samples_ch, cls, run, log_ns, block)
        writer.flush()  # close the last samples chunk: /samples and /preview chunks stay apart
        _write_preview(writer, preview_ch, run, log_ns, max_rate)
        writer.finish()
    return path


def _log_times_ns(ref: Trajectory) -> np.ndarray:
    """Sample times in integer ns, shifted to start at ≥ 0 (MCAP times are unsigned)."""
    t = ref.t - min(ref.t0_s, 0.0)
    return np.round(t * 1e9).astype(np.int64)


def _write_samples(writer: Any, channel: int, cls: type, run: Run, log_ns: np.ndarray, block: int) -> None:
    ref = run.reference
    period = 1.0 / ref.rate_hz
    for seq, k in enumerate(range(0, ref.n, block)):
        end = min(k + block, ref.n)
        msg = cls(first_sample=k, start_time_s=ref.t0_s + k / ref.rate_hz, sample_period_s=period)
        for i, name in enumerate(ref.axes):
            axis = msg.axes.add(name=name)
            axis.reference_m.extend(ref.r[k:end, i])
            axis.measured_m.extend(run.measured[k:end, i])
        msg.limiter.extend(run.limiter[k:end].tolist())
        t = int(log_ns[k])
        writer.add_message(channel, log_time=t, data=msg.SerializeToString(), publish_time=t, sequence=seq)


def _write_preview(writer: Any, channel: int, run: Run, log_ns: np.ndarray, max_rate_hz: float) -> None:
    ref = run.reference
    step = max(1, math.ceil(ref.rate_hz / max_rate_hz - 1e-9))
    idx = np.arange(0, ref.n, step)
    cols = [ref.t[idx]]
    keys = ["t_s"]
    for i, a in enumerate(ref.axes):
        cols += [ref.r[idx, i], run.measured[idx, i], (run.measured[idx, i] - ref.r[idx, i]) * 1e6]
        keys += [f"ref_{a}_m", f"meas_{a}_m", f"error_{a}_um"]
    # A %-template is ~3x faster than json.dumps per message; %r of a float is valid JSON.
    template = "{" + ",".join(f'"{k}":%r' for k in keys) + ',"limiter":%s}'
    flags = np.where(run.limiter[idx], "true", "false").tolist()
    times = log_ns[idx].tolist()
    for seq, (row, flag, t) in enumerate(zip(np.column_stack(cols).tolist(), flags, times, strict=True)):
        writer.add_message(channel, log_time=t, data=(template % (*row, flag)).encode(), publish_time=t, sequence=seq)


# --------------------------------------------------------------------------- reading


def read_run(path: str | Path) -> Run:
    """Read a run written by :func:`write_run` (or :func:`import_log`), checking every CRC the file carries.

    A complete file (one with a footer) must pass its data-section, summary and chunk CRCs, else it is refused
    as corrupt; files written before the data-section CRC (its DataEnd records 0) are checked by chunk and
    summary CRC only. A file whose writer was killed (no footer) is read sequentially up to its last complete
    chunk, with a warning saying how many samples were recovered; a chunk whose CRC fails is refused there too.
    """
    path = Path(path)
    if not path.is_file():
        raise PrecompError(f"{path}: no such file")
    try:
        with open(path, "rb") as fh:
            if fh.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                raise PrecompError(f"{path}: not an MCAP file")
            if _has_footer(fh):
                _check_crcs(fh, path)
                parts = _read_indexed(fh)
            else:
                parts = None
            if parts is None:
                fh.seek(0)
                parts = _read_sequential(fh, path)
        record, source, blocks = parts
        return _assemble(path, record, source, blocks)
    except PrecompError:
        raise
    except OSError as exc:
        raise PrecompError(f"{path}: cannot read ({exc.strerror or exc})") from None
    except Exception as exc:  # anything else the MCAP, zstd or protobuf readers raise is a damaged file
        raise PrecompError(
            f"{path}: corrupt MCAP run log ({type(exc).__name__}: {' '.join(str(exc).split())[:200]})"
        ) from None


_FOOTER_BYTES = 1 + 8 + 8 + 8 + 4  # opcode, length, summary_start, summary_offset_start, summary_crc
_DATA_END_BYTES = 1 + 8 + 4  # opcode, length, data_section_crc
_OP_FOOTER, _OP_DATA_END = 0x02, 0x0F


def _has_footer(fh: Any) -> bool:
    """Whether the file ends with a footer record and the closing magic (a complete file)."""
    size = fh.seek(0, 2)
    if size < 2 * len(MCAP_MAGIC) + _FOOTER_BYTES + _DATA_END_BYTES:
        return False
    fh.seek(size - len(MCAP_MAGIC) - _FOOTER_BYTES)
    tail = fh.read(_FOOTER_BYTES + len(MCAP_MAGIC))
    return tail[0] == _OP_FOOTER and int.from_bytes(tail[1:9], "little") == 20 and tail[-8:] == MCAP_MAGIC


def _crc32(fh: Any, start: int, end: int) -> int:
    """CRC-32 of the file's bytes [start, end), read in blocks."""
    import zlib

    fh.seek(start)
    crc, left = 0, end - start
    while left > 0:
        block = fh.read(min(left, 1 << 20))
        if not block:
            break
        crc = zlib.crc32(block, crc)
        left -= len(block)
    return crc


def _check_crcs(fh: Any, path: Path) -> None:
    """Refuse a complete file whose summary or data-section CRC (where recorded, non-zero) does not match."""
    size = fh.seek(0, 2)
    footer_at = size - len(MCAP_MAGIC) - _FOOTER_BYTES
    fh.seek(footer_at + 9)
    footer = fh.read(_FOOTER_BYTES - 9)
    summary_start = int.from_bytes(footer[0:8], "little")
    summary_crc = int.from_bytes(footer[16:20], "little")
    region = summary_start if summary_start else footer_at
    if not len(MCAP_MAGIC) + _DATA_END_BYTES <= region <= footer_at:
        raise PrecompError(f"{path}: corrupt MCAP run log (footer points outside the file)")
    if summary_crc and _crc32(fh, region, footer_at + _FOOTER_BYTES - 4) != summary_crc:
        raise PrecompError(f"{path}: corrupt MCAP run log (summary CRC mismatch)")
    data_end_at = region - _DATA_END_BYTES
    fh.seek(data_end_at)
    data_end = fh.read(_DATA_END_BYTES)
    if data_end[0] != _OP_DATA_END or int.from_bytes(data_end[1:9], "little") != 4:
        raise PrecompError(f"{path}: corrupt MCAP run log (no data-end record before the summary)")
    data_crc = int.from_bytes(data_end[9:13], "little")
    if data_crc and _crc32(fh, 0, data_end_at) != data_crc:
        raise PrecompError(f"{path}: corrupt MCAP run log (data section CRC mismatch)")
    fh.seek(0)


def _read_indexed(fh: Any) -> tuple[dict[str, str] | None, tuple[str, bytes] | None, list[bytes]] | None:
    """Read a complete file through its summary (only the /samples chunks, CRC-checked); None if it has none."""
    from mcap.reader import SeekingReader

    reader = SeekingReader(fh, validate_crcs=True)
    summary = reader.get_summary()
    if summary is None or not summary.chunk_indexes and not summary.channels:
        return None
    record = next((m.metadata for m in reader.iter_metadata() if m.name == "run"), None)
    source = next(((a.name, bytes(a.data)) for a in reader.iter_attachments()), None)
    if not any(ch.topic == SAMPLES_TOPIC for ch in summary.channels.values()):
        return record, source, []
    blocks = [msg.data for _, _, msg in reader.iter_messages(topics=[SAMPLES_TOPIC], log_time_order=False)]
    return record, source, blocks


def _read_sequential(fh: Any, path: Path) -> tuple[dict[str, str] | None, tuple[str, bytes] | None, list[bytes]]:
    """Read records in file order until the data ends or breaks off (a killed writer)."""
    from mcap.records import Attachment, Channel, Footer, Message, Metadata
    from mcap.stream_reader import CRCValidationError, StreamReader

    record: dict[str, str] | None = None
    source: tuple[str, bytes] | None = None
    samples_ids: set[int] = set()
    blocks: list[bytes] = []
    complete = False
    try:
        for rec in StreamReader(fh, skip_magic=False, validate_crcs=True).records:
            if isinstance(rec, Metadata) and rec.name == "run":
                record = dict(rec.metadata)
            elif isinstance(rec, Attachment) and source is None:
                source = (rec.name, bytes(rec.data))
            elif isinstance(rec, Channel) and rec.topic == SAMPLES_TOPIC:
                samples_ids.add(rec.id)
            elif isinstance(rec, Message) and rec.channel_id in samples_ids:
                blocks.append(rec.data)
            elif isinstance(rec, Footer):
                complete = True
    except CRCValidationError as exc:
        raise PrecompError(f"{path}: corrupt MCAP run log ({exc})") from None
    except Exception:  # the broken tail: stop at the last complete record (chunks are all-or-nothing)
        pass
    if not blocks:  # refused before any warning: the error is the one line
        raise PrecompError(f"{path}: MCAP file holds no readable {SAMPLES_TOPIC} data (truncated before any?)")
    if not complete:
        warnings.warn(
            f"{path}: log is truncated (writer killed?); read up to its last complete chunk",
            RuntimeWarning,
            stacklevel=3,
        )
    if record is None and not blocks:
        raise PrecompError(f"{path}: MCAP file holds no readable precomp run (truncated before any data?)")
    return record, source, blocks


def _assemble(path: Path, record: dict[str, str] | None, source: tuple[str, bytes] | None, blocks: list[bytes]) -> Run:
    """Decode the blocks and rebuild the run on its exact grid."""
    if not blocks:
        raise PrecompError(f"{path}: no {SAMPLES_TOPIC} data in this MCAP file (not a precomp run log?)")
    cls, _ = _samples_descriptor()
    decoded = []
    for data in blocks:
        msg = cls()
        try:
            msg.ParseFromString(data)
        except Exception as exc:  # protobuf's DecodeError
            raise PrecompError(f"{path}: corrupt {SAMPLES_TOPIC} block ({exc})") from None
        decoded.append(msg)
    decoded.sort(key=lambda m: m.first_sample)
    axes = tuple(a.name for a in decoded[0].axes)
    n_axes = len(axes)
    if n_axes == 0:
        raise PrecompError(f"{path}: {SAMPLES_TOPIC} blocks carry no axes")
    if len(set(axes)) != n_axes or not all(axes):
        raise PrecompError(f"{path}: {SAMPLES_TOPIC} blocks name their axes {list(axes)!r} (distinct names needed)")
    ref_parts, meas_parts, lim_parts = [], [], []
    expected = 0
    for msg in decoded:
        if msg.first_sample != expected:
            if msg.first_sample < expected:
                raise PrecompError(f"{path}: overlapping {SAMPLES_TOPIC} blocks at sample {msg.first_sample}")
            warnings.warn(
                f"{path}: samples {expected}..{msg.first_sample - 1} missing; read up to the gap",
                RuntimeWarning,
                stacklevel=3,
            )
            break
        if tuple(a.name for a in msg.axes) != axes:
            raise PrecompError(f"{path}: axes change within the log at sample {msg.first_sample}")
        ref = np.column_stack([np.asarray(a.reference_m, dtype=float) for a in msg.axes])
        meas = np.column_stack([np.asarray(a.measured_m, dtype=float) for a in msg.axes])
        lim = np.asarray(msg.limiter, dtype=bool)
        if not (ref.shape == meas.shape and lim.shape[0] == ref.shape[0]):
            raise PrecompError(f"{path}: inconsistent block lengths at sample {msg.first_sample}")
        ref_parts.append(ref)
        meas_parts.append(meas)
        lim_parts.append(lim)
        expected += ref.shape[0]
    r = np.concatenate(ref_parts)
    measured = np.concatenate(meas_parts)
    limiter = np.concatenate(lim_parts)
    for name, values in (("reference", r), ("measured", measured)):
        bad = ~np.isfinite(values)
        if bad.any():
            k, a = np.argwhere(bad)[0]
            raise PrecompError(f"{path}: NaN or infinite {name} position on axis {axes[a]} at sample {k}")
    if record is not None and record.get("format") == FORMAT:
        rate, t0, meta, ref_meta, n_total = _grid_of_record(path, record)
        if expected < n_total:
            warnings.warn(f"{path}: {expected} of {n_total} samples recovered", RuntimeWarning, stacklevel=3)
    else:  # no (or foreign) metadata: fall back on the blocks' own grid
        period, t0 = decoded[0].sample_period_s, decoded[0].start_time_s
        if not (period > 0 and math.isfinite(1.0 / period) and math.isfinite(t0)):
            raise PrecompError(f"{path}: {SAMPLES_TOPIC} blocks carry no valid sample period or start time")
        rate, meta, ref_meta = 1.0 / period, {}, {}
    if r.shape[0] < 2:
        raise PrecompError(f"{path}: fewer than 2 samples readable")
    reference = Trajectory(r, rate_hz=rate, t0_s=t0, axes=axes, meta=ref_meta)
    return Run(reference, measured, limiter, meta, source)


def _grid_of_record(path: Path, record: dict[str, str]) -> tuple[float, float, dict, dict, int]:
    """Rate (Hz), t0 (s), run meta, reference meta and sample count of a ``run`` metadata record."""
    try:
        rate, t0 = float(record["rate_hz"]), float(record["t0_s"])
        meta = json.loads(record["meta_json"])
        ref_meta = json.loads(record["reference_meta_json"])
        n_total = int(record["n_samples"])
    except (KeyError, ValueError, TypeError, RecursionError) as exc:
        raise PrecompError(
            f"{path}: corrupt run metadata ({type(exc).__name__}: {' '.join(str(exc).split())[:200]})"
        ) from None
    if not (isinstance(meta, dict) and isinstance(ref_meta, dict)):
        raise PrecompError(f"{path}: corrupt run metadata (meta_json is not a JSON object)")
    if not (rate > 0 and math.isfinite(rate) and math.isfinite(t0) and n_total >= 0):
        raise PrecompError(f"{path}: corrupt run metadata (rate {rate} Hz, t0 {t0} s, {n_total} samples)")
    return rate, t0, meta, ref_meta, n_total


# --------------------------------------------------------------------------- foreign logs


def import_log(path: str | Path, out_path: str | Path | None = None) -> Run:
    """Convert a foreign log into a :class:`Run`, and write it as MCAP if ``out_path`` is given.

    Formats, by suffix:

    - ``.csv``: header ``t_s,ref_x_m,ref_y_m,meas_x_m,meas_y_m`` (SI); any subset of axes with both
      ``ref_<axis>_m`` and ``meas_<axis>_m`` columns, e.g. one axis;
    - ``.mat``: the EMPS benchmark layout (MATLAB v5): ``t`` (s), ``qg`` reference (m), ``qm``
      measured (m), one axis (named ``x``).

    The time column must be uniform; NaN or a missing column is an error naming it. The original
    file travels as the run's source attachment; the limiter flags are all False (not recorded).
    """
    path = Path(path)
    if not path.is_file():
        raise PrecompError(f"{path}: no such file")
    if out_path is not None and Path(out_path).resolve() == path.resolve():
        raise PrecompError(f"{out_path}: is the log being imported; write the run to another file")
    suffix = path.suffix.lower()
    if suffix == ".csv":
        t, ref, meas, axes, fmt = *_read_csv_log(path), "csv"
    elif suffix == ".mat":
        t, ref, meas, axes, fmt = *_read_emps_mat(path), "emps-mat"
    else:
        raise PrecompError(f"{path}: unknown log format {suffix!r} (import reads .csv and EMPS-style .mat)")
    rate = uniform_rate(t, str(path))
    if abs(rate - round(rate)) < 1e-6 * rate:  # e.g. 1000.0000000000001 Hz from a rounded time column
        rate = float(round(rate))

    meta = {
        "imported_from": path.name,
        "import_format": fmt,
        "limiter_recorded": False,
        "precomp_version": __version__,
    }
    reference = Trajectory(ref, rate_hz=rate, t0_s=float(t[0]), axes=axes, meta={"source": path.name})
    run = Run(reference, meas, np.zeros(len(t), dtype=bool), meta, (path.name, path.read_bytes()))
    if out_path is not None:
        write_run(run, out_path)
    return run


def _read_csv_log(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[str, ...]]:
    cols = read_csv_columns(path, required=("t_s",))
    names = [c for c in cols if c.startswith(("ref_", "meas_")) and c.endswith("_m")]
    axes = tuple(dict.fromkeys(c.split("_", 1)[1][:-2] for c in names))
    if not axes:
        raise PrecompError(f"{path}: no ref_<axis>_m / meas_<axis>_m columns (expected t_s,ref_x_m,meas_x_m,...)")
    for a in axes:
        for c in (f"ref_{a}_m", f"meas_{a}_m"):
            if c not in cols:
                raise PrecompError(f"{path}: missing column {c} (each axis needs ref_{a}_m and meas_{a}_m)")
    ref = np.column_stack([cols[f"ref_{a}_m"] for a in axes])
    meas = np.column_stack([cols[f"meas_{a}_m"] for a in axes])
    return cols["t_s"], ref, meas, axes


def _read_emps_mat(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[str, ...]]:
    import scipy.io

    size = path.stat().st_size
    if size > MAX_NPZ_BYTES:
        raise PrecompError(f"{path}: {size / 2**20:.1f} MiB, larger than the {MAX_NPZ_BYTES / 2**20:.0f} MiB read")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # scipy's MatReadWarning on odd headers: the checks below speak
            data = scipy.io.loadmat(path, variable_names=("t", "qg", "qm"))
    except Exception as exc:  # scipy raises many kinds on damaged files (ValueError, struct, zlib, MatReadError)
        detail = " ".join(str(exc).split())[:200]
        raise PrecompError(f"{path}: not a readable MATLAB v5 file ({type(exc).__name__}: {detail})") from None
    columns = {}
    for name in ("t", "qg", "qm"):
        if name not in data:
            raise PrecompError(f"{path}: missing variable {name!r} (EMPS layout: t, qg reference, qm measured)")
        columns[name] = _mat_vector(path, name, data[name])
    if not (columns["t"].size == columns["qg"].size == columns["qm"].size):
        sizes = ", ".join(f"{k} {v.size}" for k, v in columns.items())
        raise PrecompError(f"{path}: t, qg and qm have different lengths ({sizes})")
    return columns["t"], columns["qg"][:, None], columns["qm"][:, None], ("x",)


def _mat_vector(path: Path, name: str, value: Any) -> np.ndarray:
    """A MATLAB variable as a finite real vector; strings, cells, structs, complex values and matrices refused."""
    arr = np.asarray(value)
    kind = arr.dtype.kind
    if kind == "c":
        raise PrecompError(f"{path}: variable {name} holds complex values, expected real numbers")
    if kind not in "iufb":
        what = {"U": "text", "S": "text", "O": "a cell array", "V": "a struct"}.get(kind, str(arr.dtype))
        raise PrecompError(f"{path}: variable {name} is {what}, expected a vector of numbers")
    if sum(d > 1 for d in arr.shape) > 1:
        raise PrecompError(f"{path}: variable {name} is a {' x '.join(map(str, arr.shape))} matrix, expected a vector")
    values = arr.astype(float).ravel()
    bad = ~np.isfinite(values)
    if bad.any():
        raise PrecompError(f"{path}: NaN or infinite value in variable {name} at row {int(np.argmax(bad)) + 1}")
    return values
