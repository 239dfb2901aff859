# An OPC UA server (asyncua) exposing the cell's PackML machine and PackTags to the line's SCADA/MES.
"""PackMLServer: PackTags under their standard names, commands through the one PackML machine.

Address space (namespace `config.namespace_uri`, string node ids equal to the tag paths, e.g.
`ns=2;s=Command.CntrlCmd`), under Objects/<server_name>:

    Status   StateCurrent (Int32, PackML state number), StateCurrentName, StateChangeInProcess,
             UnitModeCurrent, CurMachSpeed (Float, products per minute over speed_window_s),
             CommandRefusedReason (the last refusal, "" after a command is taken), Parameter.Product,
             ConveyorFault
    Command  CntrlCmd (Int32) + CmdChangeRequest (Boolean), UnitMode (Int32) + UnitModeChangeRequest,
             Parameter.Product (String: the product label to select), ResetConveyorFault() -> refusal ("" ok)
    Admin    ProdProcessedCount.{Count,AccCount}, ProdDefectiveCount.{Count,AccCount} (Count since the last
             Reset, AccCount since the daemon started), StopReason.{ID,Message}
    Records  the newest production records as the database holds them (appliance.plant_io.records_feed),
             read-only for every client; only when the server is given a records source

A command is a write of CntrlCmd and CmdChangeRequest = true (one request or two); the server runs it,
writes the outcome into the Status tags and sets CmdChangeRequest back to false before the write is
answered, so a client reading after its write sees the result. The same for UnitMode; a write of
Command.Parameter.Product selects the product.

Security: endpoints None and Basic256Sha256 Sign&Encrypt; the server's certificate and key are generated
into cert_dir when missing (nothing is downloaded). Anonymous sessions read, browse and subscribe; writes and
method calls need a user of users_file (scrypt hashes, see users.py) or a client certificate found in
writer_certs_dir. A refused login or command is logged.

Threads: with own_thread (the default) asyncua runs on an event loop in a thread of its own, so parsing,
encryption, scrypt and publishing never run on the daemon's loop; the machine, the controller and the counters
are only touched on the daemon's loop (commands hop to it, tag snapshots hop back; only the newest snapshot
waits, older ones are dropped).
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime
import ipaddress
import os
import socket
import threading
import time
from collections import deque
from collections.abc import Awaitable, Callable, Coroutine
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import structlog
from asyncua import Server, ua
from asyncua.common.callback import CallbackType
from asyncua.crypto import cert_gen, uacrypto
from asyncua.crypto.permission_rules import USER_TYPES, PermissionRuleset, User, UserRole
from asyncua.server.user_managers import UserManager
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from appliance.errors import ApplianceError
from appliance.plant_io import packml
from appliance.plant_io.packml import ACTING_STATES, PackMLMachine, State, Transition
from appliance.plant_io.records_feed import DEFAULT_SLOTS, record_tags
from appliance.plant_io.users import UsersFileError, UserStore
from firmware_io.runtime import clock
from firmware_io.runtime.atomic import atomic_write
from firmware_io.runtime.tasks import cancel_and_wait

log = structlog.get_logger(__name__)
T = TypeVar("T")

SERVER_CERT_FILE = "server_cert.der"
SERVER_KEY_FILE = "server_key.pem"
CERT_VALID_DAYS = 3650
CERT_RENEW_BEFORE_S = 30 * 86400.0  # a certificate this close to expiry is replaced at start
START_TIMEOUT_S = 30.0  # the server thread must be listening within this (certificate generation included)
STOP_TIMEOUT_S = 10.0
LOGIN_CHECK_INTERVAL_S = 0.25  # after a failed password check, logins are refused this long (no scrypt)
SPEED_SAMPLE_S = 1.0  # CurMachSpeed's samples of the processed count are this far apart

V = ua.VariantType
TAGS: dict[str, tuple[ua.VariantType, bool]] = {  # path -> (type, writable by clients)
    "Status.StateCurrent": (V.Int32, False),
    "Status.StateCurrentName": (V.String, False),
    "Status.StateChangeInProcess": (V.Boolean, False),
    "Status.UnitModeCurrent": (V.Int32, False),
    "Status.CurMachSpeed": (V.Float, False),
    "Status.CommandRefusedReason": (V.String, False),
    "Status.Parameter.Product": (V.String, False),
    "Status.ConveyorFault": (V.String, False),
    "Command.CntrlCmd": (V.Int32, True),
    "Command.CmdChangeRequest": (V.Boolean, True),
    "Command.UnitMode": (V.Int32, True),
    "Command.UnitModeChangeRequest": (V.Boolean, True),
    "Command.Parameter.Product": (V.String, True),
    "Admin.ProdProcessedCount.Count": (V.Int32, False),
    "Admin.ProdProcessedCount.AccCount": (V.Int32, False),
    "Admin.ProdDefectiveCount.Count": (V.Int32, False),
    "Admin.ProdDefectiveCount.AccCount": (V.Int32, False),
    "Admin.StopReason.ID": (V.Int32, False),
    "Admin.StopReason.Message": (V.String, False),
}
_DEFAULTS = {V.Int32: 0, V.Int64: 0, V.String: "", V.Boolean: False, V.Float: 0.0}
INT32_MAX = 2**31 - 1


class OpcUaError(ApplianceError):
    """The OPC UA server cannot start (address in use, unusable certificate or users file)."""


@dataclass(frozen=True, kw_only=True)
class OpcUaConfig:
    cert_dir: Path  # the server's certificate and key (generated when missing)
    host: str = "0.0.0.0"
    port: int = 4840
    users_file: Path | None = None  # None: no user can log in with a password
    writer_certs_dir: Path | None = None  # client certificates (.der/.pem) whose holders may write
    server_name: str = "appliance"
    namespace_uri: str = "urn:appliance:packml"
    own_thread: bool = True
    publish_period_s: float = 0.1  # counters are sampled this often; state changes are published at once
    speed_window_s: float = 60.0
    command_timeout_s: float = 5.0  # a command the daemon's loop has not answered by then is refused
    records_slots: int = DEFAULT_SLOTS  # the newest products shown under Records (with a records source)


@dataclass(frozen=True)
class CellCounters:
    """What the daemon counts, read on its loop every publish_period_s. Totals never go down."""

    processed_total: int = 0
    defective_total: int = 0
    product: str = ""
    stop_reason_id: int = 0  # 0: none
    stop_reason: str = ""
    conveyor_fault: str = ""  # "" when the drive is not faulted


# ---- security ----------------------------------------------------------------------------------------


class _ReadOnlyAnonymous(PermissionRuleset):
    """Anonymous sessions read, browse and subscribe; users (password or trusted certificate) also write and
    call methods; nobody changes the address space."""

    def __init__(self) -> None:
        user = {ua.NodeId(t) for t in USER_TYPES}
        self._allowed = {
            UserRole.User: user,
            UserRole.Anonymous: user - {ua.NodeId(ua.ObjectIds.WriteRequest_Encoding_DefaultBinary),
                                        ua.NodeId(ua.ObjectIds.CallRequest_Encoding_DefaultBinary)},
        }

    def check_validity(self, user: User | None, action_type_id: ua.NodeId, body: Any) -> bool:
        role = UserRole.Anonymous if user is None else user.role
        return action_type_id in self._allowed.get(role, set())


def clip(n: int) -> int:
    """An Int32 PackTag's value: counts beyond its range stay at its end rather than wrap."""
    return max(0, min(INT32_MAX, int(n)))


def _der(certificate: Any) -> bytes | None:
    if certificate is None:
        return None
    if isinstance(certificate, bytes | bytearray):
        return bytes(certificate)
    return uacrypto.der_from_x509(certificate)


def _common_name(der: bytes) -> str:
    try:
        names = x509.load_der_x509_certificate(der).subject.get_attributes_for_oid(NameOID.COMMON_NAME)
        return str(names[0].value) if names else "certificate"
    except ValueError:
        return "certificate"


class _Users(UserManager):
    """Password users from the users file (reloaded when it changes; a broken new version keeps the old
    one, logged) and writers by client certificate. Everyone else is anonymous."""

    def __init__(self, users_file: Path | None, writer_certs: dict[bytes, str]) -> None:
        self.users_file = users_file
        self.writer_certs = writer_certs
        self._store = UserStore({})
        self._mtime_ns: int | None = None
        self._next_check_s = 0.0
        if users_file is not None:
            self._store = UserStore.load(users_file)  # a bad file at start is an error
            self._mtime_ns = users_file.stat().st_mtime_ns

    def _reload(self) -> None:
        if self.users_file is None:
            return
        try:
            mtime = self.users_file.stat().st_mtime_ns
            if mtime != self._mtime_ns:
                self._store, self._mtime_ns = UserStore.load(self.users_file), mtime
                log.info("opcua.users_reloaded", path=str(self.users_file), users=len(self._store.names))
        except (OSError, UsersFileError) as exc:
            log.error("opcua.users_file_unusable", path=str(self.users_file), error=str(exc),
                      kept=len(self._store.names))

    def get_user(self, iserver: Any, username: str | None = None, password: str | None = None,
                 certificate: Any = None) -> User | None:
        if username is not None:
            if time.monotonic() < self._next_check_s:
                log.warning("opcua.login_refused", user=username,
                            reason=f"a login failed less than {LOGIN_CHECK_INTERVAL_S:g} s ago: try again")
                return None
            self._reload()
            if self._store.verify(username, password or ""):
                log.info("opcua.login", user=username)
                return User(role=UserRole.User, name=username)
            self._next_check_s = time.monotonic() + LOGIN_CHECK_INTERVAL_S
            log.warning("opcua.login_refused", user=username, reason="unknown user or wrong password")
            return None
        der = _der(certificate)
        if der is not None and der in self.writer_certs:
            name = self.writer_certs[der]
            log.info("opcua.login", certificate=name)
            return User(role=UserRole.User, name=f"cert:{name}")
        return User(role=UserRole.Anonymous)


def load_writer_certs(directory: Path | None) -> dict[bytes, str]:
    """DER bytes -> common name of every .der/.pem certificate in `directory`."""
    if directory is None:
        return {}
    out: dict[bytes, str] = {}
    try:
        paths = sorted(p for p in directory.iterdir() if p.suffix.lower() in (".der", ".pem", ".crt"))
    except OSError as exc:
        raise OpcUaError(f"{directory}: cannot list the writer certificates: {exc.strerror or exc}") from exc
    for path in paths:
        try:
            data = path.read_bytes()
            cert = (x509.load_pem_x509_certificate(data) if data.lstrip().startswith(b"-----")
                    else x509.load_der_x509_certificate(data))
        except (OSError, ValueError) as exc:
            raise OpcUaError(f"{path}: not a readable X.509 certificate: {exc}") from exc
        der = uacrypto.der_from_x509(cert)
        out[der] = _common_name(der)
    return out


def application_uri(config: OpcUaConfig) -> str:
    return f"urn:{socket.gethostname()}:appliance:{config.server_name}"


def ensure_server_certificate(config: OpcUaConfig) -> tuple[Path, Path]:
    """The server's certificate and key in cert_dir, generated (self-signed, RSA 2048) when missing, for
    another application URI, or expiring within CERT_RENEW_BEFORE_S."""
    cert_path, key_path = config.cert_dir / SERVER_CERT_FILE, config.cert_dir / SERVER_KEY_FILE
    uri = application_uri(config)
    try:
        config.cert_dir.mkdir(parents=True, exist_ok=True)
        if key_path.exists() and cert_path.exists() and _certificate_fits(cert_path, uri):
            return cert_path, key_path
        key = cert_gen.generate_private_key()
        host = socket.gethostname()
        names: list[x509.GeneralName] = [x509.UniformResourceIdentifier(uri), x509.DNSName(host)]
        with contextlib.suppress(ValueError):
            names.append(x509.IPAddress(ipaddress.ip_address(config.host)))
        cert = cert_gen.generate_self_signed_app_certificate(
            key, uri, {"organizationName": "appliance"}, names,
            extended=[ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH], days=CERT_VALID_DAYS)
        pem = cert_gen.dump_private_key_as_pem(key)

        def write_key(fh: Any) -> None:
            os.fchmod(fh.fileno(), 0o600)  # before the key is in it
            fh.write(pem)

        atomic_write(key_path, write_key)
        der = uacrypto.der_from_x509(cert)
        atomic_write(cert_path, lambda fh: fh.write(der))
    except OSError as exc:
        raise OpcUaError(f"{config.cert_dir}: cannot keep the server certificate there: "
                         f"{exc.strerror or exc}") from exc
    log.info("opcua.certificate_generated", path=str(cert_path), application_uri=uri)
    return cert_path, key_path


def _certificate_fits(cert_path: Path, uri: str) -> bool:
    try:
        cert = x509.load_der_x509_certificate(cert_path.read_bytes())
        sans = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except (OSError, ValueError, x509.ExtensionNotFound):
        return False
    left_s = (cert.not_valid_after_utc - datetime.datetime.now(datetime.UTC)).total_seconds()
    return uri in sans.get_values_for_type(x509.UniformResourceIdentifier) and left_s > CERT_RENEW_BEFORE_S


# ---- the daemon's side ------------------------------------------------------------------------------


class _CellSide:
    """Runs on the daemon's loop: commands into the machine, tag values out of the machine and counters."""

    def __init__(self, config: OpcUaConfig, machine: PackMLMachine, controller: object,
                 counters: Callable[[], CellCounters],
                 records: Callable[[], dict[str, Any]] | None = None) -> None:
        self.config, self.machine, self.controller, self.counters = config, machine, controller, counters
        self.records = records
        self.refused_reason = ""
        self.changed = asyncio.Event()
        self._base = (0, 0)  # totals at the last Reset
        self._speed_samples: deque[tuple[float, int]] = deque()
        self._unsubscribe = machine.subscribe(self._on_transition)

    def close(self) -> None:
        self._unsubscribe()

    def _on_transition(self, t: Transition) -> None:
        if t.to_state is State.RESETTING:
            c = self.counters()
            self._base = (c.processed_total, c.defective_total)
        self.changed.set()

    def _speed_per_min(self, now_s: float, total: int) -> float:
        samples = self._speed_samples
        if not samples or now_s - samples[-1][0] >= SPEED_SAMPLE_S:
            samples.append((now_s, total))
        while len(samples) > 2 and now_s - samples[1][0] >= self.config.speed_window_s:
            samples.popleft()
        t0, n0 = samples[0]
        return 60.0 * (total - n0) / (now_s - t0) if now_s - t0 >= SPEED_SAMPLE_S else 0.0

    def snapshot(self) -> dict[str, Any]:
        m, c = self.machine, self.counters()
        return {
            "Status.StateCurrent": int(m.state),
            "Status.StateCurrentName": m.state.label,
            "Status.StateChangeInProcess": m.state in ACTING_STATES,
            "Status.UnitModeCurrent": int(m.unit_mode),
            "Status.CurMachSpeed": self._speed_per_min(clock.monotonic_s(), c.processed_total),
            "Status.CommandRefusedReason": self.refused_reason,
            "Status.Parameter.Product": c.product,
            "Status.ConveyorFault": c.conveyor_fault,
            "Admin.ProdProcessedCount.Count": clip(c.processed_total - self._base[0]),
            "Admin.ProdProcessedCount.AccCount": clip(c.processed_total),
            "Admin.ProdDefectiveCount.Count": clip(c.defective_total - self._base[1]),
            "Admin.ProdDefectiveCount.AccCount": clip(c.defective_total),
            "Admin.StopReason.ID": clip(c.stop_reason_id),
            "Admin.StopReason.Message": c.stop_reason,
            **(self.records() if self.records is not None else {}),
        }

    async def _outcome(self, what: str, user: str, reason: str | None) -> tuple[str | None, dict[str, Any]]:
        self.refused_reason = reason or ""
        if reason is None:
            log.info("opcua.command", command=what, user=user, state=self.machine.state.label)
        else:
            log.warning("opcua.command_refused", command=what, user=user, reason=reason)
        return reason, self.snapshot()

    async def control(self, command: int, user: str) -> tuple[str | None, dict[str, Any]]:
        reason = await packml.dispatch(self.machine, self.controller, command, source=f"opcua:{user}")
        return await self._outcome(f"CntrlCmd {command}", user, reason)

    async def unit_mode(self, mode: int, user: str) -> tuple[str | None, dict[str, Any]]:
        reason = self.machine.mode_refusal(mode)
        if reason is None:
            self.machine.set_unit_mode(mode, source=f"opcua:{user}")
        return await self._outcome(f"UnitMode {mode}", user, reason)

    async def product(self, label: str, user: str) -> tuple[str | None, dict[str, Any]]:
        reason = await packml.select_product(self.machine, self.controller, label, source=f"opcua:{user}")
        return await self._outcome(f"product {label!r}", user, reason)

    async def conveyor_reset(self, user: str) -> tuple[str | None, dict[str, Any]]:
        reason = await packml.reset_conveyor_fault(self.controller, source=f"opcua:{user}")
        return await self._outcome("ResetConveyorFault", user, reason)


# ---- the asyncua side -------------------------------------------------------------------------------


class _UaSide:
    """Runs on the server's loop: the asyncua Server, its address space, and client writes."""

    def __init__(self, config: OpcUaConfig, cell: _CellSide, hop: Callable[[Coroutine[Any, Any, T]],
                                                                           Awaitable[T]]) -> None:
        self.config, self.cell, self.hop = config, cell, hop
        self.server = Server()
        self.tags = dict(TAGS)
        if cell.records is not None:
            records = record_tags(config.records_slots)
            self.tags.update({path: (vtype, False) for path, vtype in records.items()})
        self.nodes: dict[str, ua.NodeId] = {}
        self.values: dict[str, Any] = {}
        self._latest: dict[str, Any] | None = None
        self._draining = False
        self._lock = threading.Lock()  # _latest and _draining: offered on the daemon's loop, drained here
        self.loop: asyncio.AbstractEventLoop | None = None

    async def start(self, snapshot: dict[str, Any]) -> None:
        self.loop = asyncio.get_running_loop()
        cfg, srv = self.config, self.server
        cert_path, key_path = await asyncio.to_thread(ensure_server_certificate, cfg)
        users = _Users(cfg.users_file, load_writer_certs(cfg.writer_certs_dir))
        await srv.init()
        srv.iserver.set_user_manager(users)
        srv.set_endpoint(f"opc.tcp://{cfg.host}:{cfg.port}")
        srv.set_server_name(cfg.server_name)
        await srv.set_application_uri(application_uri(cfg))
        await srv.load_certificate(str(cert_path))
        await srv.load_private_key(str(key_path))
        srv.set_security_policy([ua.SecurityPolicyType.NoSecurity,
                                 ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt],
                                permission_ruleset=_ReadOnlyAnonymous())  # type: ignore[arg-type]
        srv.set_identity_tokens([ua.AnonymousIdentityToken, ua.UserNameIdentityToken, ua.X509IdentityToken])
        idx = await srv.register_namespace(cfg.namespace_uri)
        await self._build(idx, snapshot)
        srv.subscribe_server_callback(CallbackType.PostWrite, self._on_post_write)
        try:
            await srv.start()
        except OSError as exc:
            raise OpcUaError(f"cannot listen on {cfg.host}:{cfg.port}: {exc.strerror or exc}") from exc

    async def stop(self) -> None:
        await self.server.stop()

    async def _build(self, idx: int, snapshot: dict[str, Any]) -> None:
        root = await self.server.nodes.objects.add_object(ua.NodeId(self.config.server_name, idx),
                                                          ua.QualifiedName(self.config.server_name, idx))
        folders: dict[str, Any] = {"": root}
        for path, (vtype, writable) in self.tags.items():
            parts = path.split(".")
            for depth in range(1, len(parts)):
                key = ".".join(parts[:depth])
                if key not in folders:
                    folders[key] = await folders[".".join(parts[:depth - 1])].add_object(
                        ua.NodeId(key, idx), ua.QualifiedName(parts[depth - 1], idx))
            value = snapshot[path] if path in snapshot else _DEFAULTS[vtype]
            var = await folders[".".join(parts[:-1])].add_variable(
                ua.NodeId(path, idx), ua.QualifiedName(parts[-1], idx), ua.Variant(value, vtype))
            if writable:
                await var.set_writable()
            self.nodes[path] = var.nodeid
            self.values[path] = value
        await folders["Command"].add_method(ua.NodeId("Command.ResetConveyorFault", idx),
                                            ua.QualifiedName("ResetConveyorFault", idx),
                                            self._reset_conveyor_fault, [], [V.String])

    # ---- tag values (snapshots from the daemon's loop) -----------------------------------------------

    def offer(self, snapshot: dict[str, Any]) -> None:
        """Called from any thread: publish `snapshot` (only the newest waits; older ones are dropped)."""
        loop = self.loop
        with self._lock:
            self._latest = snapshot
            if self._draining or loop is None:
                return
            self._draining = True
        loop.call_soon_threadsafe(lambda: loop.create_task(self._drain()))

    async def _drain(self) -> None:
        with self._lock:
            self._draining = False
            snapshot, self._latest = self._latest, None
        if snapshot is not None:
            await self.apply(snapshot)

    async def apply(self, snapshot: dict[str, Any]) -> None:
        for path, value in snapshot.items():
            if self.values.get(path) != value:
                await self._write(path, value)

    async def _write(self, path: str, value: Any) -> None:
        self.values[path] = value
        await self.server.write_attribute_value(self.nodes[path],
                                                ua.DataValue(ua.Variant(value, self.tags[path][0])))

    # ---- client writes and calls ---------------------------------------------------------------------

    async def _on_post_write(self, event: Any, _dispatcher: Any) -> None:
        if not event.is_external:
            return
        user = getattr(event.user, "name", None) or "anonymous"
        written: dict[str, Any] = {}
        by_id = {nid: path for path, nid in self.nodes.items()}
        for wv, status in zip(event.request_params.NodesToWrite, event.response_params, strict=False):
            path = by_id.get(wv.NodeId)
            if path is not None and wv.AttributeId == ua.AttributeIds.Value and status.is_good():
                value = wv.Value.Value.Value if wv.Value.Value is not None else None
                self.values[path] = value
                written[path] = value
        if written.get("Command.UnitModeChangeRequest") is True:
            await self._run(self.cell.unit_mode(int(self.values["Command.UnitMode"]), user))
            await self._write("Command.UnitModeChangeRequest", False)
        if "Command.Parameter.Product" in written:
            await self._run(self.cell.product(str(written["Command.Parameter.Product"] or ""), user))
        if written.get("Command.CmdChangeRequest") is True:
            await self._run(self.cell.control(int(self.values["Command.CntrlCmd"]), user))
            await self._write("Command.CmdChangeRequest", False)

    async def _run(self, work: Coroutine[Any, Any, tuple[str | None, dict[str, Any]]]) -> str | None:
        try:
            reason, snapshot = await asyncio.wait_for(self.hop(work), self.config.command_timeout_s)
        except TimeoutError:
            reason = f"the cell did not answer within {self.config.command_timeout_s:g} s"
            log.error("opcua.command_timeout", timeout_s=self.config.command_timeout_s)
            await self._write("Status.CommandRefusedReason", reason)
            return reason
        await self.apply(snapshot)
        return reason

    async def _reset_conveyor_fault(self, _parent: ua.NodeId) -> list[ua.Variant]:
        reason = await self._run(self.cell.conveyor_reset("opcua"))
        return [ua.Variant(reason or "", V.String)]


# ---- the server ---------------------------------------------------------------------------------------


class PackMLServer:
    """The OPC UA server of one cell. start() and stop() on the daemon's loop; `machine` is the PackML
    machine the panel and the daemon command too, `controller` the cell (packml.Controller), `counters` a
    callable returning CellCounters, `records` (optional) one returning the Records tags' values
    (records_feed.RecordsFeed.values: call `records_changed()` when they change)."""

    def __init__(self, config: OpcUaConfig, machine: PackMLMachine, controller: object,
                 counters: Callable[[], CellCounters],
                 records: Callable[[], dict[str, Any]] | None = None) -> None:
        self.config = config
        self.cell = _CellSide(config, machine, controller, counters, records)
        self.ua: _UaSide | None = None
        self._cell_loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._publisher: asyncio.Task[None] | None = None

    def records_changed(self) -> None:
        """On the daemon's loop: the records source has new values; publish them now."""
        self.cell.changed.set()

    @property
    def endpoint_url(self) -> str:
        return f"opc.tcp://{self.config.host}:{self.config.port}"

    async def start(self) -> None:
        self._cell_loop = asyncio.get_running_loop()
        ua_side = _UaSide(self.config, self.cell, self._hop)
        snapshot = self.cell.snapshot()
        if self.config.own_thread:
            started: asyncio.Future[None] = self._cell_loop.create_future()
            self._thread = threading.Thread(target=self._serve, args=(ua_side, snapshot, started),
                                            name="opcua-server", daemon=True)
            self._thread.start()
            try:
                await asyncio.wait_for(asyncio.shield(started), START_TIMEOUT_S)
            except TimeoutError:
                raise OpcUaError(f"the OPC UA server did not start within {START_TIMEOUT_S:g} s") from None
        else:
            await ua_side.start(snapshot)
        self.ua = ua_side
        self._publisher = self._cell_loop.create_task(self._publish(), name="opcua-publish")
        log.info("opcua.started", endpoint=self.endpoint_url, own_thread=self.config.own_thread,
                 users_file=str(self.config.users_file) if self.config.users_file else None)

    def _serve(self, ua_side: _UaSide, snapshot: dict[str, Any], started: asyncio.Future[None]) -> None:
        """The server thread: its own loop, until stop() stops it."""
        cell_loop = self._cell_loop
        assert cell_loop is not None
        loop = asyncio.new_event_loop()
        try:
            try:
                loop.run_until_complete(ua_side.start(snapshot))
            except BaseException as exc:  # handed to start() on the daemon's loop
                failure = exc
                cell_loop.call_soon_threadsafe(lambda: started.done() or started.set_exception(failure))
                return
            cell_loop.call_soon_threadsafe(lambda: started.done() or started.set_result(None))
            loop.run_forever()
            loop.run_until_complete(ua_side.stop())
        finally:
            pending = asyncio.all_tasks(loop)  # sessions' and subscriptions' tasks asyncua leaves behind
            for task in pending:
                task.cancel()
            with contextlib.suppress(Exception):
                loop.run_until_complete(asyncio.gather(*pending, return_exceptions=True))
                loop.run_until_complete(loop.shutdown_asyncgens())
            loop.close()

    def _hop(self, work: Coroutine[Any, Any, T]) -> Awaitable[T]:
        """From the server's loop to the daemon's: where the cell side runs."""
        if not self.config.own_thread:
            return work
        assert self._cell_loop is not None
        return asyncio.wrap_future(asyncio.run_coroutine_threadsafe(work, self._cell_loop))

    async def _publish(self) -> None:
        period_s = self.config.publish_period_s
        next_s = clock.monotonic_s()
        while True:
            next_s += period_s
            # asyncio.timeout, not wait_for: Python 3.11's wait_for drops a cancellation that arrives as the
            # event is set (stop() right after a state change would then wait forever for this task).
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(max(0.0, next_s - clock.monotonic_s())):
                    await self.cell.changed.wait()
            self.cell.changed.clear()
            if clock.monotonic_s() > next_s + period_s:
                next_s = clock.monotonic_s()  # late: do not try to catch up
            assert self.ua is not None
            self.ua.offer(self.cell.snapshot())

    async def stop(self) -> None:
        if self._publisher is not None:
            await cancel_and_wait([self._publisher])
            self._publisher = None
        ua_side, self.ua = self.ua, None
        self.cell.close()
        if self._thread is not None:
            if ua_side is not None and ua_side.loop is not None:
                ua_side.loop.call_soon_threadsafe(ua_side.loop.stop)
            await asyncio.to_thread(self._thread.join, STOP_TIMEOUT_S)
            self._thread = None
        elif ua_side is not None:
            await ua_side.stop()
        log.info("opcua.stopped", endpoint=self.endpoint_url)
