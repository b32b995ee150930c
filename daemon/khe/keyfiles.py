"""Key files: the public key, the decryption key and the homomorphic-operation key, one file each.

    DIR/pk.json    public key           mode 0644   plant and controller
    DIR/skd.json   decryption key sk_d  mode 0600   plant only
    DIR/skh.json   hom.-operation key   mode 0600   controller only

Each file is JSON: ``{"format": "khe-stage/key/v1", "kind": ..., "fingerprint": ..., ...}`` with
every number as a lowercase hex string.  ``fingerprint`` names the key set (a digest of pk) so
that keys of different sets are never combined.  A secret key file that the group or others can
read is refused on load, as OpenSSH refuses a readable private key.  Keys are never logged: the
key classes print as ``<secret>``.
"""
from __future__ import annotations

import json
import os
import stat
from pathlib import Path

from khe_stage.daemon.errors import UserError
from khe_stage.daemon.khe.types import DecryptionKey, HomomorphicKey, PublicKey

FORMAT = "khe-stage/key/v1"
PK_FILE, SKD_FILE, SKH_FILE = "pk.json", "skd.json", "skh.json"


class KeyFileError(UserError):
    """A key file that is missing, malformed, of the wrong kind or too readable."""


def _write(path: Path, doc: dict, mode: int, overwrite: bool) -> None:
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
    try:
        fd = os.open(path, flags, mode)
    except FileExistsError:
        raise KeyFileError(f"{path} exists; refusing to overwrite a key (use --force)") from None
    with os.fdopen(fd, "w") as fh:
        os.fchmod(fh.fileno(), mode)  # the umask must not widen or narrow what we ask for
        json.dump(doc, fh, indent=1)
        fh.write("\n")
        fh.flush()
        os.fsync(fh.fileno())


def _hexdoc(kind: str, fingerprint: str, obj, fields) -> dict:
    doc = {"format": FORMAT, "kind": kind, "fingerprint": fingerprint}
    doc.update({f: format(int(getattr(obj, f)), "x") for f in fields})
    return doc


_PK_FIELDS = ("p", "g0", "g1", "s", "s_hat", "s_tilde0", "s_tilde1")
_SKD_FIELDS = ("k0", "k1", "k_hat0", "k_hat1", "k_tilde00", "k_tilde01", "k_tilde10", "k_tilde11")
_SKH_FIELDS = ("k_tilde00", "k_tilde01", "k_tilde10", "k_tilde11")


def _make_folders(folder: Path) -> None:
    """Create ``folder`` and any missing parents as 0700, whatever the umask (a umask of 0777
    would otherwise leave a folder nobody can use); folders that exist are left as they are."""
    missing = []
    while not folder.exists():
        missing.append(folder)
        folder = folder.parent
    for f in reversed(missing):
        f.mkdir()
        os.chmod(f, 0o700)


def write_keys(directory, pk: PublicKey, skd: DecryptionKey, skh: HomomorphicKey, overwrite: bool = False) -> dict:
    """Write the three key files into ``directory`` (created 0700 if missing); return their paths."""
    d = Path(directory)
    return write_key_files(d / PK_FILE, d / SKD_FILE, d / SKH_FILE, pk, skd, skh, overwrite)


def write_key_files(pk_path, skd_path, skh_path, pk, skd, skh, overwrite: bool = False) -> dict:
    """Write the three key files at the given paths (parent folders created 0700)."""
    paths = {"pk": Path(pk_path), "skd": Path(skd_path), "skh": Path(skh_path)}
    for path in paths.values():
        _make_folders(path.parent)
    fp = pk.fingerprint()
    _write(paths["pk"], _hexdoc("public", fp, pk, _PK_FIELDS), 0o644, overwrite)
    skd_doc = _hexdoc("decryption", fp, skd, _SKD_FIELDS)
    if skd.alpha is not None:
        skd_doc["alpha"] = format(int(skd.alpha), "x")
    _write(paths["skd"], skd_doc, 0o600, overwrite)
    _write(paths["skh"], _hexdoc("homomorphic", fp, skh, _SKH_FIELDS), 0o600, overwrite)
    return paths


def check_secret_file(path) -> None:
    """A secret key file must exist and be neither readable nor writable by group or others."""
    path = Path(path)
    try:
        st = path.stat()
    except FileNotFoundError:
        raise KeyFileError(f"{path}: no such key file") from None
    if st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise KeyFileError(
            f"{path}: secret key file is accessible by group or others (mode {stat.S_IMODE(st.st_mode):04o}); "
            f"run 'chmod 600 {path}'"
        )


def _read(path, kind: str, secret: bool) -> dict:
    path = Path(path)
    if secret:
        check_secret_file(path)
    elif not path.exists():
        raise KeyFileError(f"{path}: no such key file")
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise KeyFileError(f"{path}: not a readable key file ({exc.__class__.__name__})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise KeyFileError(f"{path}: not a {FORMAT} file")
    if doc.get("kind") != kind:
        raise KeyFileError(f"{path}: holds a {doc.get('kind')!r} key, expected a {kind!r} key")
    return doc


def _ints(path, doc: dict, fields) -> dict:
    try:
        return {f: int(doc[f], 16) for f in fields}
    except (KeyError, TypeError, ValueError):
        # Name the file, never the value: this may be a secret.
        raise KeyFileError(f"{path}: missing or malformed field among {', '.join(fields)}") from None


def load_public_key(path) -> PublicKey:
    doc = _read(path, "public", secret=False)
    pk = PublicKey(**_ints(path, doc, _PK_FIELDS))
    if doc.get("fingerprint") != pk.fingerprint():
        raise KeyFileError(f"{path}: fingerprint does not match the key's contents")
    return pk


def _check_set(path, doc: dict, pk: PublicKey | None) -> None:
    if pk is not None and doc.get("fingerprint") != pk.fingerprint():
        raise KeyFileError(f"{path}: belongs to key set {doc.get('fingerprint')}, not {pk.fingerprint()}")


def load_decryption_key(path, pk: PublicKey | None = None) -> DecryptionKey:
    """sk_d; its optional ``alpha`` (log_g0 g1, see `DecryptionKey`) is checked against pk when given."""
    doc = _read(path, "decryption", secret=True)
    _check_set(path, doc, pk)
    fields = _ints(path, doc, _SKD_FIELDS)
    if "alpha" in doc:
        alpha = _ints(path, doc, ("alpha",))["alpha"]
        if pk is not None and pow(pk.g0, alpha, pk.p) != pk.g1:
            raise KeyFileError(f"{path}: field alpha does not belong to this public key (g0^alpha ≠ g1)")
        fields["alpha"] = alpha
    return DecryptionKey(**fields)


def load_homomorphic_key(path, pk: PublicKey | None = None) -> HomomorphicKey:
    doc = _read(path, "homomorphic", secret=True)
    _check_set(path, doc, pk)
    return HomomorphicKey(**_ints(path, doc, _SKH_FIELDS))
