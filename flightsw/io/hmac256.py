"""The pose tag checked without allocation: truncated HMAC-SHA256 through libcrypto.

Why not ``hmac``/``hashlib``: every call makes objects (an HMAC object, two hash
objects, the digest's bytes, the slice compared), and the pose input runs in the
500 Hz tick, which makes none (flightsw.tick, "the hot-path rules";
tests/flightsw/tick/test_hot_path.py checks it to the byte, with the free lists of
tuples, lists and dicts emptied). So the tag of a signed pose packet
(flightsw.wire: HMAC-SHA256(pose key, bytes 0..63), its first 8 bytes) is computed
here by OpenSSL's libcrypto, the library ``_hashlib`` itself is linked against,
called through :mod:`ctypes` in a way that makes no Python object:

- HMAC's two key-dependent SHA-256 states (key ^ ipad and key ^ opad, each one
  compressed block) are computed once, in :class:`TagChecker`'s constructor, into
  ctypes buffers; a packet then costs a copy of the inner state into a work context
  (``memcpy``), ``SHA256_Update`` over its 64 signed bytes, ``SHA256_Final``, the same
  for the outer state over the 32-byte inner digest, and a comparison of the first 8
  bytes, byte by byte (ints below 256 are CPython's cached ones; the differences are
  OR-ed together, so the time does not say where a forged tag first differs);
- each C function is called as ``fn(*args)`` with a tuple of arguments made once:
  a ctypes function is not vectorcall-able, so CPython hands it that tuple as it is
  (a call with the arguments written out would build a new tuple every time);
- every argument converts without an object being made: ``ctypes.byref`` objects
  (made once, of preallocated buffers: ctypes copies their pointer as it is) and
  small ints; ``argtypes`` is left unset (a declared ``c_void_p`` argument would make
  a converter's object per call) and ``restype = None`` (a result would be an int,
  of a pointer's size: an allocation);
- the functions come from :class:`ctypes.PyDLL`: called with the GIL held (a few
  hundred nanoseconds each), so the loop thread never hands the GIL to another
  thread (the log writer) in the middle of a tick only to wait to get it back.

``SHA256_Init/Update/Final`` are deprecated in OpenSSL 3 but exported by every build
of libcrypto 1.1 and 3 that Debian and Raspberry Pi OS ship (a build without them:
the next candidate, then the fallback). Where no libcrypto can be loaded, or its
result differs from :mod:`hmac`'s on a known vector (checked at construction),
:class:`TagChecker` uses :mod:`hmac` instead and says so: ``backend`` is
``"libcrypto"`` or ``"hashlib"`` (correct, but allocating per signed packet).

Requirements (tests/flightsw/io/test_posein_signed.py, test_pose_signing_edges.py):
HMAC-1 the tag equals ``flightsw.wire.pose_tag`` for any key and packet, on both backends; HMAC-2 a check
with libcrypto makes no object (tracemalloc and flightsw.host.allocprobe).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import hashlib
import hmac

from flightsw.wire import POSE_SIGNED_PART, POSE_TAG_SIZE

__all__ = ["TagChecker", "libcrypto", "BACKENDS"]

BACKENDS = ("libcrypto", "hashlib")
_CTX = 256          # bytes reserved for a SHA256_CTX (112 in OpenSSL 1.0 to 3.x):
                    # copied whole, and 256 is still one of CPython's cached ints
_BLOCK = 64         # SHA-256's block: HMAC's pads
_DIGEST = 32
_SIGNED = POSE_SIGNED_PART
_TAG = POSE_TAG_SIZE

_lib: object = None        # the loaded library (False: none could be), found once


def _candidates() -> list[str]:
    """Where libcrypto may be, the most trusted first: the very library ``_hashlib``
    (hence ``hashlib``) runs on, as this process mapped it; then the linker's name
    for it; then the sonames of OpenSSL 3 and 1.1."""
    names = []
    try:
        import _hashlib  # noqa: F401 - loads libcrypto into the process, if it uses one

        with open("/proc/self/maps", encoding="ascii", errors="replace") as maps:
            for line in maps:
                path = line.rsplit(None, 1)[-1] if line.count(" ") >= 5 else ""
                if "/libcrypto" in path and path not in names:
                    names.append(path)
    except (ImportError, OSError):
        pass
    found = ctypes.util.find_library("crypto")
    for name in (found, "libcrypto.so.3", "libcrypto.so.1.1", "libcrypto.so"):
        if name and name not in names:
            names.append(name)
    return names


def _load(name: str):
    """The three SHA-256 functions of the library ``name`` (PyDLL: the GIL held), or
    None."""
    try:
        lib = ctypes.PyDLL(name)
        fns = (lib.SHA256_Init, lib.SHA256_Update, lib.SHA256_Final)
    except (OSError, AttributeError):
        return None
    for f in fns:
        f.restype = None       # nothing made of the result
    return fns


def libcrypto():
    """``(path, (SHA256_Init, SHA256_Update, SHA256_Final))`` of the first libcrypto
    that loads and computes HMAC-SHA256 as :mod:`hmac` does, or None. Found once."""
    global _lib
    if _lib is None:
        _lib = False
        for name in _candidates():
            fns = _load(name)
            if fns is not None and _agrees(fns):
                _lib = (name, fns)
                break
    return _lib or None


# memcpy, with no result and no declared arguments (ctypes.memmove declares both).
_memcpy = ctypes.PYFUNCTYPE(None)(ctypes.cast(ctypes.memmove, ctypes.c_void_p).value)


class _Native:
    """HMAC-SHA256 of one key, through libcrypto, over 64 bytes at the start of one
    buffer, without making an object per call."""

    def __init__(self, fns, key: bytes, packet):
        init, update, final = fns
        if len(key) > _BLOCK:
            key = hashlib.sha256(key).digest()
        key = key.ljust(_BLOCK, b"\0")
        self._inner = ctypes.create_string_buffer(_CTX)
        self._outer = ctypes.create_string_buffer(_CTX)
        self._work = ctypes.create_string_buffer(_CTX)
        self._digest = ctypes.create_string_buffer(_DIGEST)
        self._mac = ctypes.create_string_buffer(_DIGEST)
        for ctx, pad in ((self._inner, 0x36), (self._outer, 0x5C)):
            init(ctypes.byref(ctx))
            update(ctypes.byref(ctx), bytes(b ^ pad for b in key), _BLOCK)
        # The packet's buffer (a bytearray): a ctypes view of its first byte.
        self._packet = ctypes.c_char.from_buffer(packet)
        work = ctypes.byref(self._work)
        digest = ctypes.byref(self._digest)
        self._update, self._final = update, final
        self._calls = (
            (_memcpy, (work, ctypes.byref(self._inner), _CTX)),
            (update, (work, ctypes.byref(self._packet), _SIGNED)),
            (final, (digest, work)),
            (_memcpy, (work, ctypes.byref(self._outer), _CTX)),
            (update, (work, digest, _DIGEST)),
            (final, (ctypes.byref(self._mac), work)),
        )
        (self._c0, self._a0), (self._c1, self._a1), (self._c2, self._a2), \
            (self._c3, self._a3), (self._c4, self._a4), (self._c5, self._a5) = self._calls
        self.mac = memoryview(self._mac).cast("B")     # the last MAC, 32 bytes

    def compute(self) -> None:
        """HMAC of the buffer's first 64 bytes into :attr:`mac`. Allocates nothing."""
        self._c0(*self._a0)
        self._c1(*self._a1)
        self._c2(*self._a2)
        self._c3(*self._a3)
        self._c4(*self._a4)
        self._c5(*self._a5)


def _agrees(fns) -> bool:
    """Whether the library's HMAC equals :mod:`hmac`'s on a few keys and packets."""
    try:
        for k in range(3):
            key = bytes((7 * k + i) & 0xFF for i in range(32))
            buf = bytearray((31 * k + 3 * i) & 0xFF for i in range(_SIGNED + 16))
            n = _Native(fns, key, buf)
            n.compute()
            want = hmac.new(key, bytes(buf[:_SIGNED]), hashlib.sha256).digest()
            if bytes(n.mac) != want:
                return False
        return True
    except (OSError, ValueError, TypeError, AttributeError, ctypes.ArgumentError):
        return False


class TagChecker:
    """Checks the tag of the signed pose packet held in ``packet`` (a bytearray the
    pose input reads datagrams into: the signed part at 0..63, the tag at 64..71)
    against ``key`` (the 32-byte pose key, flightsw.wire.pose_key).

    ``backend``: "libcrypto" (no allocation per check) or "hashlib" (the fallback:
    libcrypto not found, or ``native=False``)."""

    def __init__(self, key: bytes, packet: bytearray, native: bool = True):
        if len(key) != 32:
            raise ValueError(f"TagChecker: expected a 32-byte pose key, got {len(key)} bytes")
        if len(packet) < _SIGNED + _TAG:
            raise ValueError(f"TagChecker: expected a buffer of at least {_SIGNED + _TAG} "
                             f"bytes, got {len(packet)}")
        self._key = key
        self._packet = packet
        self._pv = memoryview(packet)
        found = libcrypto() if native else None
        if found is not None:
            self.backend = "libcrypto"
            self.library = found[0]
            self._native = _Native(found[1], key, packet)
            self._mac = self._native.mac
        else:
            self.backend = "hashlib"
            self.library = None
            self._native = None

    def check(self) -> bool:
        """Whether the packet's tag is right. libcrypto: allocates nothing."""
        if self._native is None:
            return self._check_hashlib()
        self._native.compute()
        m = self._mac
        p = self._pv
        d = ((m[0] ^ p[64]) | (m[1] ^ p[65]) | (m[2] ^ p[66]) | (m[3] ^ p[67])
             | (m[4] ^ p[68]) | (m[5] ^ p[69]) | (m[6] ^ p[70]) | (m[7] ^ p[71]))
        return d == 0

    def _check_hashlib(self) -> bool:
        p = self._pv
        mac = hmac.new(self._key, p[:_SIGNED], hashlib.sha256).digest()
        return hmac.compare_digest(mac[:_TAG], p[_SIGNED:_SIGNED + _TAG])
