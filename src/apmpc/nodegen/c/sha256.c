/* SHA-256 (FIPS 180-4, section 6.2) and HMAC-SHA256 (RFC 2104). */
#include "sha256.h"

static const uint32_t K256[64] = {
    0x428a2f98u, 0x71374491u, 0xb5c0fbcfu, 0xe9b5dba5u, 0x3956c25bu, 0x59f111f1u, 0x923f82a4u,
    0xab1c5ed5u, 0xd807aa98u, 0x12835b01u, 0x243185beu, 0x550c7dc3u, 0x72be5d74u, 0x80deb1feu,
    0x9bdc06a7u, 0xc19bf174u, 0xe49b69c1u, 0xefbe4786u, 0x0fc19dc6u, 0x240ca1ccu, 0x2de92c6fu,
    0x4a7484aau, 0x5cb0a9dcu, 0x76f988dau, 0x983e5152u, 0xa831c66du, 0xb00327c8u, 0xbf597fc7u,
    0xc6e00bf3u, 0xd5a79147u, 0x06ca6351u, 0x14292967u, 0x27b70a85u, 0x2e1b2138u, 0x4d2c6dfcu,
    0x53380d13u, 0x650a7354u, 0x766a0abbu, 0x81c2c92eu, 0x92722c85u, 0xa2bfe8a1u, 0xa81a664bu,
    0xc24b8b70u, 0xc76c51a3u, 0xd192e819u, 0xd6990624u, 0xf40e3585u, 0x106aa070u, 0x19a4c116u,
    0x1e376c08u, 0x2748774cu, 0x34b0bcb5u, 0x391c0cb3u, 0x4ed8aa4au, 0x5b9cca4fu, 0x682e6ff3u,
    0x748f82eeu, 0x78a5636fu, 0x84c87814u, 0x8cc70208u, 0x90befffau, 0xa4506cebu, 0xbef9a3f7u,
    0xc67178f2u};

#define ROTR(x, n) (((x) >> (n)) | ((x) << (32 - (n))))

static void compress(uint32_t h[8], const uint8_t *p)
{
    uint32_t w[16], a, b, c, d, e, f, g, hh, t1, t2;
    int j;
    for (j = 0; j < 16; ++j)
        w[j] = (uint32_t)p[4 * j] << 24 | (uint32_t)p[4 * j + 1] << 16
             | (uint32_t)p[4 * j + 2] << 8 | (uint32_t)p[4 * j + 3];
    a = h[0]; b = h[1]; c = h[2]; d = h[3]; e = h[4]; f = h[5]; g = h[6]; hh = h[7];
    for (j = 0; j < 64; ++j) {
        uint32_t wj;
        if (j < 16) {
            wj = w[j];
        } else {        /* the message schedule in a ring of 16 words */
            uint32_t w15 = w[(j - 15) & 15], w2 = w[(j - 2) & 15];
            uint32_t s0 = ROTR(w15, 7) ^ ROTR(w15, 18) ^ (w15 >> 3);
            uint32_t s1 = ROTR(w2, 17) ^ ROTR(w2, 19) ^ (w2 >> 10);
            wj = w[j & 15] = w[j & 15] + s0 + w[(j - 7) & 15] + s1;
        }
        t1 = hh + (ROTR(e, 6) ^ ROTR(e, 11) ^ ROTR(e, 25)) + ((e & f) ^ (~e & g)) + K256[j] + wj;
        t2 = (ROTR(a, 2) ^ ROTR(a, 13) ^ ROTR(a, 22)) + ((a & b) ^ (a & c) ^ (b & c));
        hh = g; g = f; f = e; e = d + t1; d = c; c = b; b = a; a = t1 + t2;
    }
    h[0] += a; h[1] += b; h[2] += c; h[3] += d; h[4] += e; h[5] += f; h[6] += g; h[7] += hh;
}

void apmpc_sha256_init(apmpc_sha256_ctx *s)
{
    static const uint32_t h0[8] = {0x6a09e667u, 0xbb67ae85u, 0x3c6ef372u, 0xa54ff53au,
                                   0x510e527fu, 0x9b05688cu, 0x1f83d9abu, 0x5be0cd19u};
    int j;
    for (j = 0; j < 8; ++j)
        s->h[j] = h0[j];
    s->length = 0;
    s->used = 0;
}

void apmpc_sha256_update(apmpc_sha256_ctx *s, const uint8_t *data, size_t len)
{
    s->length += len;
    while (len > 0) {
        if (s->used == 0 && len >= APMPC_SHA256_BLOCK) {
            compress(s->h, data);
            data += APMPC_SHA256_BLOCK;
            len -= APMPC_SHA256_BLOCK;
            continue;
        }
        s->block[s->used++] = *data++;
        --len;
        if (s->used == APMPC_SHA256_BLOCK) {
            compress(s->h, s->block);
            s->used = 0;
        }
    }
}

void apmpc_sha256_final(apmpc_sha256_ctx *s, uint8_t out[APMPC_SHA256_SIZE])
{
    uint64_t bits = s->length * 8u;
    int j;
    s->block[s->used++] = 0x80;
    if (s->used > 56) {
        while (s->used < APMPC_SHA256_BLOCK)
            s->block[s->used++] = 0;
        compress(s->h, s->block);
        s->used = 0;
    }
    while (s->used < 56)
        s->block[s->used++] = 0;
    for (j = 0; j < 8; ++j)
        s->block[56 + j] = (uint8_t)(bits >> (56 - 8 * j));
    compress(s->h, s->block);
    for (j = 0; j < 8; ++j) {
        out[4 * j] = (uint8_t)(s->h[j] >> 24);
        out[4 * j + 1] = (uint8_t)(s->h[j] >> 16);
        out[4 * j + 2] = (uint8_t)(s->h[j] >> 8);
        out[4 * j + 3] = (uint8_t)s->h[j];
    }
}

void apmpc_sha256(const uint8_t *data, size_t len, uint8_t out[APMPC_SHA256_SIZE])
{
    apmpc_sha256_ctx s;
    apmpc_sha256_init(&s);
    apmpc_sha256_update(&s, data, len);
    apmpc_sha256_final(&s, out);
}

void apmpc_hmac_prepare(apmpc_hmac_key *k, const uint8_t *key, size_t key_len)
{
    uint8_t pad[APMPC_SHA256_BLOCK];
    uint8_t hashed[APMPC_SHA256_SIZE];
    size_t j;
    if (key_len > APMPC_SHA256_BLOCK) {         /* a long key is hashed first */
        apmpc_sha256(key, key_len, hashed);
        key = hashed;
        key_len = APMPC_SHA256_SIZE;
    }
    for (j = 0; j < APMPC_SHA256_BLOCK; ++j)
        pad[j] = (uint8_t)((j < key_len ? key[j] : 0) ^ 0x36);
    apmpc_sha256_init(&k->inner);
    apmpc_sha256_update(&k->inner, pad, APMPC_SHA256_BLOCK);
    for (j = 0; j < APMPC_SHA256_BLOCK; ++j)
        pad[j] ^= 0x36 ^ 0x5c;
    apmpc_sha256_init(&k->outer);
    apmpc_sha256_update(&k->outer, pad, APMPC_SHA256_BLOCK);
}

void apmpc_hmac_sha256(const apmpc_hmac_key *k, const uint8_t *data, size_t len,
                       uint8_t out[APMPC_SHA256_SIZE])
{
    apmpc_sha256_ctx s = k->inner;
    uint8_t inner[APMPC_SHA256_SIZE];
    apmpc_sha256_update(&s, data, len);
    apmpc_sha256_final(&s, inner);
    s = k->outer;
    apmpc_sha256_update(&s, inner, APMPC_SHA256_SIZE);
    apmpc_sha256_final(&s, out);
}

int apmpc_tag_equal(const uint8_t *a, const uint8_t *b, size_t len)
{
    uint8_t diff = 0;
    size_t j;
    for (j = 0; j < len; ++j)
        diff |= (uint8_t)(a[j] ^ b[j]);
    return diff == 0;
}
