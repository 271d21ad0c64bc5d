/* SHA-256 (FIPS 180-4) and HMAC-SHA256 (RFC 2104), portable C99: no heap, no OS calls. */
#ifndef APMPC_SHA256_H
#define APMPC_SHA256_H

#include <stddef.h>
#include <stdint.h>

#define APMPC_SHA256_SIZE 32
#define APMPC_SHA256_BLOCK 64

typedef struct {
    uint32_t h[8];
    uint64_t length;            /* bytes hashed so far */
    uint8_t block[APMPC_SHA256_BLOCK];
    size_t used;                /* bytes in block */
} apmpc_sha256_ctx;

void apmpc_sha256_init(apmpc_sha256_ctx *s);
void apmpc_sha256_update(apmpc_sha256_ctx *s, const uint8_t *data, size_t len);
void apmpc_sha256_final(apmpc_sha256_ctx *s, uint8_t out[APMPC_SHA256_SIZE]);
void apmpc_sha256(const uint8_t *data, size_t len, uint8_t out[APMPC_SHA256_SIZE]);

/* HMAC-SHA256 with a key prepared once (the padded inner and outer states). */
typedef struct {
    apmpc_sha256_ctx inner, outer;
} apmpc_hmac_key;

void apmpc_hmac_prepare(apmpc_hmac_key *k, const uint8_t *key, size_t key_len);
void apmpc_hmac_sha256(const apmpc_hmac_key *k, const uint8_t *data, size_t len,
                       uint8_t out[APMPC_SHA256_SIZE]);
/* 1 if the two tags are equal, compared in constant time. */
int apmpc_tag_equal(const uint8_t *a, const uint8_t *b, size_t len);

#endif
