import json
import os
import stat
import subprocess
import sys

import pytest

from khe_stage.daemon.khe import keyfiles
from khe_stage.daemon.khe.types import DecryptionKey


def mode(path):
    return stat.S_IMODE(os.stat(path).st_mode)


def test_three_separate_files_secret_ones_0600(tmp_path, keyset):
    pk, skd, skh = keyset
    old = os.umask(0)  # even a permissive umask must not widen the secret files
    try:
        paths = keyfiles.write_keys(tmp_path / "k", pk, skd, skh)
    finally:
        os.umask(old)
    assert mode(paths["skd"]) == 0o600 and mode(paths["skh"]) == 0o600 and mode(paths["pk"]) == 0o644
    assert keyfiles.load_public_key(paths["pk"]) == pk
    assert keyfiles.load_decryption_key(paths["skd"], pk) == skd
    assert keyfiles.load_homomorphic_key(paths["skh"], pk) == skh
    # the homomorphic key file holds no decryption exponent
    doc = json.loads(paths["skh"].read_text())
    assert set(doc) == {"format", "kind", "fingerprint", "k_tilde00", "k_tilde01", "k_tilde10", "k_tilde11"}


def test_readable_secret_key_is_refused_with_a_clear_message(tmp_path, keyset):
    pk, skd, skh = keyset
    paths = keyfiles.write_keys(tmp_path, pk, skd, skh)
    os.chmod(paths["skd"], 0o640)
    with pytest.raises(keyfiles.KeyFileError, match="chmod 600"):
        keyfiles.load_decryption_key(paths["skd"])
    os.chmod(paths["skh"], 0o604)
    with pytest.raises(keyfiles.KeyFileError, match="group or others"):
        keyfiles.load_homomorphic_key(paths["skh"])


def test_wrong_kind_wrong_set_and_garbage_are_refused(tmp_path, keyset, small_keyset):
    pk, skd, skh = keyset
    paths = keyfiles.write_keys(tmp_path / "a", pk, skd, skh)
    other = keyfiles.write_keys(tmp_path / "b", *small_keyset)
    with pytest.raises(keyfiles.KeyFileError, match="expected a 'decryption' key"):
        keyfiles.load_decryption_key(paths["skh"])
    with pytest.raises(keyfiles.KeyFileError, match="key set"):
        keyfiles.load_decryption_key(other["skd"], pk)
    paths["skd"].write_text("{broken")
    with pytest.raises(keyfiles.KeyFileError, match="not a readable key file"):
        keyfiles.load_decryption_key(paths["skd"])
    with pytest.raises(keyfiles.KeyFileError, match="no such key file"):
        keyfiles.load_public_key(tmp_path / "missing.json")


def test_alpha_is_optional_and_checked_against_the_public_key(tmp_path, keyset, small_keyset):
    pk, skd, skh = keyset
    paths = keyfiles.write_keys(tmp_path, pk, skd, skh)
    doc = json.loads(paths["skd"].read_text())
    assert int(doc["alpha"], 16) == skd.alpha and "alpha" not in json.loads(paths["skh"].read_text())
    del doc["alpha"]  # a key file from before α was kept: loads, and Dec takes the general path
    paths["skd"].write_text(json.dumps(doc))
    assert keyfiles.load_decryption_key(paths["skd"], pk).alpha is None
    doc["alpha"] = format(small_keyset[1].alpha, "x")
    paths["skd"].write_text(json.dumps(doc))
    with pytest.raises(keyfiles.KeyFileError, match="alpha does not belong"):
        keyfiles.load_decryption_key(paths["skd"], pk)


def test_existing_keys_are_not_overwritten(tmp_path, keyset):
    keyfiles.write_keys(tmp_path, *keyset)
    with pytest.raises(keyfiles.KeyFileError, match="refusing to overwrite"):
        keyfiles.write_keys(tmp_path, *keyset)


def test_malformed_field_error_does_not_echo_the_value(tmp_path, keyset):
    pk, skd, skh = keyset
    paths = keyfiles.write_keys(tmp_path, pk, skd, skh)
    doc = json.loads(paths["skd"].read_text())
    secret = doc["k1"]
    doc["k0"] = "zz" + secret
    paths["skd"].write_text(json.dumps(doc))
    with pytest.raises(keyfiles.KeyFileError) as err:
        keyfiles.load_decryption_key(paths["skd"])
    assert secret not in str(err.value)


def test_keygen_command(tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "khe_stage.tools.cli", "keygen", "--bits", "120", "--out", str(tmp_path / "keys")],
        capture_output=True, text=True, check=True,
    )
    assert "120-bit p" in out.stdout
    pk = keyfiles.load_public_key(tmp_path / "keys" / "pk.json")
    skd = keyfiles.load_decryption_key(tmp_path / "keys" / "skd.json", pk)
    assert pk.bits == 120 and isinstance(skd, DecryptionKey)
    for name in ("skd.json", "skh.json"):
        assert mode(tmp_path / "keys" / name) == 0o600
        # nothing secret on the terminal
        assert json.loads((tmp_path / "keys" / name).read_text())["k_tilde00"] not in out.stdout + out.stderr
