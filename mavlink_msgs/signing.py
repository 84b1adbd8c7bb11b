"""MAVLink 2 message signing (the MAVLink signing spec; pymavlink signs what we send).

A signed frame carries a 13-byte block after its CRC: link id (1 byte), a 48-bit timestamp in 10 µs units
since 2015-01-01 00:00 UTC, and the first 6 bytes of SHA-256(key + frame up to the timestamp).  A receiver
accepts a frame when the hash matches and its timestamp is newer than the last one seen on its stream
(link id, system, component); a stream it has not seen must be no more than a minute older than its own
clock.  That is what makes a recorded frame useless to replay.

The check is here rather than pymavlink's ``MAVLink.check_signature`` because that one records a stream's
timestamp *before* it compares the hash: one forged frame with a timestamp far ahead locks the genuine
sender out of its own stream.  Here a frame moves its stream's timestamp only once its hash is good.

Keys: ``key_from_file`` reads a 32-byte key the way operators hold one: 64 hex digits, or a passphrase that
is hashed with SHA-256 as MAVProxy's ``signing setup PASSPHRASE`` / ``signing key PASSPHRASE`` do, so the
same passphrase file serves both.
"""
from __future__ import annotations

import hashlib
import os
import stat
import time
from pathlib import Path

EPOCH_2015 = 1420070400        # s: the signing timestamp's origin
TICKS_PER_S = 100_000          # 10 µs units
NEW_STREAM_WINDOW = 60 * TICKS_PER_S   # a new stream may be this much older than our clock (the spec's minute)
SIGNED_FLAG = 0x01             # MAVLINK_IFLAG_SIGNED in incompat_flags
SIGNATURE_LEN = 13
V2_MARKER = 0xFD

SIGNED, UNSIGNED, BAD_SIGNATURE, REPLAY = "signed", "unsigned", "bad signature", "replayed"


class SigningKeyError(ValueError):
    """A signing key file that cannot be used (the message names the file)."""


def passphrase_to_key(passphrase: str) -> bytes:
    """MAVProxy's mapping (modules/mavproxy_signing.py): SHA-256 of the ASCII passphrase."""
    return hashlib.sha256(passphrase.encode("ascii")).digest()


def key_from_file(path: str) -> tuple[bytes, list[str]]:
    """(key, warnings) from a key file: 64 hex digits, else a passphrase (first line, stripped)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="ascii").strip()
    except FileNotFoundError:
        raise SigningKeyError(f"signing key {path!r}: no such file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise SigningKeyError(f"signing key {path!r}: cannot read it as ASCII text: {e}") from None
    line = text.splitlines()[0].strip() if text else ""
    if not line:
        raise SigningKeyError(f"signing key {path!r}: empty (write a passphrase or 64 hex digits in it)")
    warnings = []
    if os.name == "posix" and p.stat().st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        warnings.append(f"signing key {path!r} is readable by other users (chmod 600 it)")
    if len(line) == 64:
        try:
            return bytes.fromhex(line), warnings
        except ValueError:
            pass
    if any(c.isspace() for c in line) or not line.isascii():
        # MAVProxy's `signing key` takes one word: with a space the two sides would hold different keys and
        # every signed frame would be dropped as a bad signature.
        raise SigningKeyError(f"signing key {path!r}: the passphrase must be one ASCII word (MAVProxy's "
                              f"'signing key PASSPHRASE' takes one), or 64 hex digits")
    return passphrase_to_key(line), warnings


def now_ticks(wall: float | None = None) -> int:
    """The signing clock: 10 µs units since 2015 (never before it)."""
    return int(max((time.time() if wall is None else wall) - EPOCH_2015, 0.0) * TICKS_PER_S)


def enable_outgoing(encoder, key: bytes, link_id: int = 0) -> None:
    """Make a pymavlink encoder sign every frame it packs (pymavlink advances the timestamp per frame)."""
    encoder.signing.secret_key = key
    encoder.signing.sign_outgoing = True
    encoder.signing.link_id = link_id
    encoder.signing.timestamp = max(encoder.signing.timestamp, now_ticks())


def is_signed(raw: bytes) -> bool:
    return len(raw) > SIGNATURE_LEN + 12 and raw[0] == V2_MARKER and bool(raw[2] & SIGNED_FLAG)


class SignatureCheck:
    """One receiving link's signature state: the newest timestamp of each stream it has accepted."""

    def __init__(self, key: bytes):
        self.key = key
        self.streams: dict[tuple[int, int, int], int] = {}
        self.counts = {SIGNED: 0, UNSIGNED: 0, BAD_SIGNATURE: 0, REPLAY: 0}

    def check(self, raw: bytes, wall: float | None = None) -> str:
        """SIGNED, UNSIGNED, BAD_SIGNATURE or REPLAY for one whole frame's bytes."""
        if not is_signed(raw):
            verdict = UNSIGNED
        else:
            sig = raw[-SIGNATURE_LEN:]
            link_id = sig[0]
            ts = int.from_bytes(sig[1:7], "little")
            if hashlib.sha256(self.key + raw[:-6]).digest()[:6] != sig[7:]:
                verdict = BAD_SIGNATURE
            else:
                stream = (link_id, raw[5], raw[6])        # link id, system, component
                last = self.streams.get(stream)
                if last is not None and ts <= last:
                    verdict = REPLAY
                elif last is None and ts + NEW_STREAM_WINDOW < now_ticks(wall):
                    verdict = REPLAY                      # a "new" stream from more than a minute ago
                else:
                    self.streams[stream] = ts
                    verdict = SIGNED
        self.counts[verdict] += 1
        return verdict
