"""SHA-256 and HMAC-SHA256 of the C plant node (src/apmpc/nodegen/c/sha256.c): the published
test vectors (FIPS 180-4's examples, RFC 4231's test cases) and agreement with Python's
``hashlib`` and ``hmac`` on random messages and keys of every length around the block size.
Skipped, with the reason, without a C compiler."""

from __future__ import annotations

import hashlib
import hmac
import random

import pytest

from apmpc.nodegen.host import c_compiler, hmac_sha256, sha256, sha256_library

pytestmark = pytest.mark.skipif(c_compiler() is None, reason="no C compiler (cc, gcc, clang)")

# FIPS 180-4 / the NIST examples of SHA-256 (one block, two blocks, a million a's)
FIPS = [
    (b"abc", "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"),
    (b"abcdbcdecdefdefgefghfghighijhijkijkljklmklmnlmnomnopnopq",
     "248d6a61d20638b8e5c026930c3e6039a33ce45964ff2167f6ecedd419db06c1"),
    (b"a" * 1_000_000, "cdc76e5c9914fb9281a1c7e284d73e67f1809a48a497200e046d39ccc7112cd0"),
    (b"", "e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855"),
]
# RFC 4231, test cases 1-7 (case 5: the tag truncated to 128 bits)
RFC4231 = [
    (b"\x0b" * 20, b"Hi There",
     "b0344c61d8db38535ca8afceaf0bf12b881dc200c9833da726e9376c2e32cff7"),
    (b"Jefe", b"what do ya want for nothing?",
     "5bdcc146bf60754e6a042426089575c75a003f089d2739839dec58b964ec3843"),
    (b"\xaa" * 20, b"\xdd" * 50,
     "773ea91e36800e46854db8ebd09181a72959098b3ef8c122d9635514ced565fe"),
    (bytes(range(1, 26)), b"\xcd" * 50,
     "82558a389a443c0ea4cc819899f2083a85f0faa3e578f8077a2e3ff46729665b"),
    (b"\x0c" * 20, b"Test With Truncation", "a3b6167473100ee06e0c796c2955552b"),
    (b"\xaa" * 131, b"Test Using Larger Than Block-Size Key - Hash Key First",
     "60e431591ee0b67f0d8a26aacbf5b77f8e0bc6213728c5140546040f0ee37f54"),
    (b"\xaa" * 131, b"This is a test using a larger than block-size key and a larger than "
     b"block-size data. The key needs to be hashed before being used by the HMAC algorithm.",
     "9b09ffa71b942fcb27635fbcd5b0e944bfdc63644f0713938a7f51535c3a35e2"),
]


@pytest.fixture(scope="module")
def lib(tmp_path_factory):
    return sha256_library(tmp_path_factory.mktemp("sha256"))


@pytest.mark.parametrize(("message", "digest"), FIPS, ids=["abc", "two-blocks", "million-a",
                                                          "empty"])
def test_sha256_fips_180_4_examples(lib, message, digest):
    assert sha256(lib, message).hex() == digest


@pytest.mark.parametrize(("key", "data", "tag"), RFC4231, ids=[f"case-{j}" for j in range(1, 8)])
def test_hmac_sha256_rfc_4231_vectors(lib, key, data, tag):
    assert hmac_sha256(lib, key, data).hex()[:len(tag)] == tag


def test_sha256_and_hmac_agree_with_python_around_the_block_size(lib):
    """Every message length 0-300 (the padding's edge cases at 55, 56, 63, 64 bytes) and key
    lengths 0-200 (a key longer than the 64-byte block is hashed first)."""
    rng = random.Random(4231)
    for size in range(301):
        msg = rng.randbytes(size)
        assert sha256(lib, msg) == hashlib.sha256(msg).digest(), size
    for size in range(201):
        key, msg = rng.randbytes(size), rng.randbytes(rng.randrange(300))
        assert hmac_sha256(lib, key, msg) == hmac.new(key, msg, hashlib.sha256).digest(), size
