-- 0002: engineers' logins on the fleet's pages (fleet/users.py), as on a station: users
-- with one role and an argon2id hash, sessions held by the browser as a random token of
-- which only the SHA-256 is stored, and the audit log of logins.

CREATE TABLE users (
    id             integer GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    username       text NOT NULL UNIQUE CHECK (username <> '' AND length(username) <= 64),
    role           text NOT NULL CHECK (role IN ('operator', 'engineer', 'admin')),
    password_hash  text NOT NULL,
    disabled       boolean NOT NULL DEFAULT false,
    created_at     timestamptz NOT NULL DEFAULT now(),
    last_login_at  timestamptz
);

CREATE TABLE sessions (
    token_hash  text PRIMARY KEY,                   -- sha256 hex of the cookie token
    user_id     integer NOT NULL REFERENCES users (id) ON DELETE CASCADE,
    csrf_token  text NOT NULL,
    created_at  timestamptz NOT NULL DEFAULT now(),
    expires_at  timestamptz NOT NULL
);
CREATE INDEX sessions_expiry ON sessions (expires_at);

CREATE TABLE audit_log (
    id        bigint GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    ts        timestamptz NOT NULL DEFAULT now(),
    username  text,
    action    text NOT NULL,
    target    text NOT NULL DEFAULT '',
    ip        text
);
