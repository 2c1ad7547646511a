"""The multi-host configuration the README documents: a router on TLS with a certificate signed by
a private CA, clients that trust that CA, and a client that does not being refused."""

import shutil
import subprocess
import sys
import time

import pytest
from helpers import free_port, wait_for

from moddec.common.wire.session import RouterUnreachable, SessionConfig, open_session

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl to make certificates")


def _certificates(d):
    run = lambda *a: subprocess.run(a, cwd=d, check=True, capture_output=True)  # noqa: E731
    run("openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca-key.pem", "-out", "ca.pem", "-days", "2",
        "-subj", "/CN=moddec-test-ca")
    run("openssl", "req", "-newkey", "rsa:2048", "-nodes", "-keyout", "router-key.pem", "-out", "router.csr", "-subj", "/CN=localhost")
    (d / "ext.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    run("openssl", "x509", "-req", "-in", "router.csr", "-CA", "ca.pem", "-CAkey", "ca-key.pem", "-CAcreateserial",
        "-out", "router.pem", "-days", "2", "-extfile", "ext.cnf")
    (d / "router.json5").write_text(f'{{transport: {{link: {{tls: {{listen_certificate: "{d}/router.pem", '
                                    f'listen_private_key: "{d}/router-key.pem"}}}}}}}}')
    (d / "client.json5").write_text(f'{{transport: {{link: {{tls: {{root_ca_certificate: "{d}/ca.pem"}}}}}}}}')


@pytest.mark.slow
def test_clients_talk_through_a_tls_router_and_strangers_are_refused(tmp_path):
    _certificates(tmp_path)
    endpoint = f"tls/localhost:{free_port()}"
    router = subprocess.Popen([sys.executable, "-m", "moddec", "router", "--listen", endpoint, "--zenoh-config",
                               str(tmp_path / "router.json5")], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        trusted = SessionConfig(connect=(endpoint,), config_file=str(tmp_path / "client.json5"), connect_timeout_s=20)
        a, b = open_session(trusted), open_session(trusted)
        got = []
        b.declare_subscriber("moddec/tls/x", lambda s: got.append(s.payload.to_bytes()))
        time.sleep(0.3)
        a.put("moddec/tls/x", b"over tls")
        wait_for(lambda: got == [b"over tls"], 10, "the message through the TLS router")
        a.close()
        b.close()
        with pytest.raises(RouterUnreachable, match="cannot reach the router"):
            open_session(SessionConfig(connect=(endpoint,), connect_timeout_s=3))  # no CA: the handshake fails
    finally:
        router.terminate()
        router.wait(timeout=10)
