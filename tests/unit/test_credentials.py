"""Credentials for a router with access control: the file format, the errors that name the file,
how a session config carries them, and `aba credentials`."""

from __future__ import annotations

import stat
import subprocess
import sys
from pathlib import Path

import pytest

from aba_runtime.transport import CREDENTIALS_ENV, Credentials, client_config, load_credentials

from ..conftest import ROOT


def test_a_credentials_file_is_one_user_password_line(tmp_path: Path) -> None:
    f = tmp_path / "brain"
    f.write_text("# the brain's\nbrain:s3cr:et\n")
    c = load_credentials(f)
    assert (c.user, c.password) == ("brain", "s3cr:et")  # the password may hold a colon
    assert "s3cr" not in repr(c)


@pytest.mark.parametrize(("text", "why"), [("", "one line"), ("brain\n", "one line"), ("a:b\nc:d\n", "one line"),
                                           (":pw\n", "non-empty"), ("brain:\n", "non-empty")])
def test_a_bad_credentials_file_is_refused_naming_it(tmp_path: Path, text: str, why: str) -> None:
    f = tmp_path / "creds"
    f.write_text(text)
    with pytest.raises(ValueError, match=why) as info:
        load_credentials(f)
    assert str(f) in str(info.value)
    with pytest.raises(ValueError, match="cannot read"):
        load_credentials(tmp_path / "missing")


def test_the_session_config_carries_them_and_the_environment_names_them(tmp_path: Path,
                                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    f = tmp_path / "monitor"
    f.write_text("monitor:pw\n")
    monkeypatch.delenv(CREDENTIALS_ENV, raising=False)
    assert client_config("tcp/127.0.0.1:1").credentials is None
    monkeypatch.setenv(CREDENTIALS_ENV, str(f))
    assert client_config("tcp/127.0.0.1:1").credentials == Credentials("monitor", "pw")
    explicit = Credentials("brain", "x")
    conf = client_config("tcp/127.0.0.1:1", credentials=explicit).to_zenoh()
    assert '"brain"' in conf.get_json("transport/auth/usrpwd/user")


def test_a_service_with_a_missing_credentials_file_exits_2_naming_it(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, "-m", "services.expert", "--credentials", str(tmp_path / "nope"),
                           "--connect", "tcp/127.0.0.1:1"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "nope" in proc.stderr and "cannot read" in proc.stderr


def test_aba_credentials_writes_private_files_and_refuses_to_overwrite(tmp_path: Path) -> None:
    out = tmp_path / "secrets"
    run = [sys.executable, "-m", "aba", "credentials", "--out", str(out)]
    assert subprocess.run(run, cwd=ROOT, capture_output=True, timeout=60).returncode == 0
    users = (out / "users").read_text().splitlines()
    assert sorted(u.split(":")[0] for u in users) == ["brain", "expert", "monitor", "robot"]
    for role in ("brain", "expert", "monitor", "robot"):
        assert load_credentials(out / role).user == role
        assert stat.S_IMODE((out / role).stat().st_mode) == 0o600
    assert set(users) == {(out / r).read_text().strip() for r in ("brain", "expert", "monitor", "robot")}
    again = subprocess.run(run, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert again.returncode == 2 and "--force" in again.stderr


def test_force_leaves_0600_files_and_replaces_a_symlink_without_following_it(tmp_path: Path) -> None:
    from aba.credentials import write_credentials

    out = tmp_path / "secrets"
    out.mkdir()
    (out / "brain").write_text("old:one\n")
    (out / "brain").chmod(0o644)  # an existing, world-readable file
    target = tmp_path / "elsewhere"
    target.write_text("keep me\n")
    (out / "monitor").symlink_to(target)  # a symlink where a secret goes
    write_credentials(out)
    assert stat.S_IMODE((out / "brain").stat().st_mode) == 0o600
    assert load_credentials(out / "brain").user == "brain"
    assert not (out / "monitor").is_symlink() and stat.S_IMODE((out / "monitor").stat().st_mode) == 0o600
    assert target.read_text() == "keep me\n"  # not written through the link
    assert sorted(p.name for p in out.iterdir()) == ["brain", "expert", "monitor", "robot", "users"]  # no temp left


def test_aba_up_credentials_need_a_router() -> None:
    proc = subprocess.run([sys.executable, "-m", "aba", "up", "--credentials", "secrets"], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "--router" in proc.stderr


def test_aba_credentials_tls_makes_a_ca_and_a_router_certificate_it_signed(tmp_path: Path) -> None:
    from cryptography import x509
    from cryptography.hazmat.primitives.asymmetric import ec

    from aba.credentials import write_tls
    from aba_runtime.transport import check_tls_ca

    files = write_tls(tmp_path, ["127.0.0.1", "zenohd"], days=2)
    assert {f.name for f in files} == {"ca.pem", "ca.key", "router.pem", "router.key"}
    assert all(stat.S_IMODE(f.stat().st_mode) == 0o600 for f in files)
    ca = x509.load_pem_x509_certificate((tmp_path / "ca.pem").read_bytes())
    cert = x509.load_pem_x509_certificate((tmp_path / "router.pem").read_bytes())
    ca.public_key().verify(cert.signature, cert.tbs_certificate_bytes, ec.ECDSA(cert.signature_hash_algorithm))
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert [str(a) for a in san.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]
    assert san.get_values_for_type(x509.DNSName) == ["zenohd"]
    assert check_tls_ca(tmp_path / "ca.pem") == str(tmp_path / "ca.pem")
    with pytest.raises(ValueError, match="not a PEM certificate"):
        check_tls_ca(tmp_path / "router.key")
