//! The two database backends behind one statement API: [`Db`] (a SQLite or a PostgreSQL pool,
//! chosen at run time from `database_url`), [`Conn`] (where a statement runs: a pool or an open
//! transaction), [`query`] (a statement with its bound [`Arg`]s) and [`Row`] (a result row of
//! either backend, read with the same typed `get` as a sqlx row).
//!
//! Statements are written once in SQLite's placeholder syntax (`?`, `?N`); on PostgreSQL they
//! are rewritten to `$N` before they run ([`pg_sql`]). Where the dialects differ in more than
//! placeholders (the claim's `FOR UPDATE SKIP LOCKED`, say), the caller asks [`Conn::backend`]
//! and passes the statement of that backend. Values keep their types on both: integers are
//! 64-bit (`INTEGER` in SQLite, `BIGINT` in PostgreSQL), reals `f64`, text and bytes as they are;
//! a decode that does not fit is an error, not a silent conversion (the reason for not using
//! sqlx's `Any` driver).

use sqlx::postgres::{PgConnection, PgPool, PgRow};
use sqlx::sqlite::{SqliteConnection, SqlitePool, SqliteRow};
use sqlx::{AssertSqlSafe, Decode, Postgres, Row as _, Sqlite, Type};

/// Which engine a connection speaks.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Backend {
    Sqlite,
    Postgres,
}

impl Backend {
    pub fn as_str(self) -> &'static str {
        match self {
            Backend::Sqlite => "sqlite",
            Backend::Postgres => "postgres",
        }
    }
}

/// A connection pool of either backend.
#[derive(Clone, Debug)]
pub enum Db {
    Sqlite(SqlitePool),
    Postgres(PgPool),
}

impl Db {
    pub fn backend(&self) -> Backend {
        match self {
            Db::Sqlite(_) => Backend::Sqlite,
            Db::Postgres(_) => Backend::Postgres,
        }
    }

    /// The SQLite pool, for SQLite-only tools (backup, query plans).
    pub fn as_sqlite(&self) -> Option<&SqlitePool> {
        match self {
            Db::Sqlite(p) => Some(p),
            Db::Postgres(_) => None,
        }
    }

    /// The pool as a statement target.
    pub fn conn(&self) -> Conn<'_> {
        match self {
            Db::Sqlite(p) => Conn::SqlitePool(p),
            Db::Postgres(p) => Conn::PgPool(p),
        }
    }

    pub async fn close(&self) {
        match self {
            Db::Sqlite(p) => p.close().await,
            Db::Postgres(p) => p.close().await,
        }
    }
}

/// Where a statement runs.
pub enum Conn<'c> {
    SqlitePool(&'c SqlitePool),
    PgPool(&'c PgPool),
    Sqlite(&'c mut SqliteConnection),
    Postgres(&'c mut PgConnection),
}

impl Conn<'_> {
    pub fn backend(&self) -> Backend {
        match self {
            Conn::SqlitePool(_) | Conn::Sqlite(_) => Backend::Sqlite,
            Conn::PgPool(_) | Conn::Postgres(_) => Backend::Postgres,
        }
    }
}

/// One bound value. Booleans are stored as 0/1 integers on both backends (the schema's
/// convention), so a row reads the same wherever it was written.
#[derive(Clone, Debug, PartialEq)]
pub enum Arg {
    I64(Option<i64>),
    F64(Option<f64>),
    Text(Option<String>),
    Bytes(Option<Vec<u8>>),
}

/// A Rust value that binds as one [`Arg`]; `null` is the typed NULL of its kind.
pub trait IntoArg {
    fn into_arg(self) -> Arg;
    fn null() -> Arg;
}

macro_rules! int_arg {
    ($($t:ty),*) => {$(
        impl IntoArg for $t {
            fn into_arg(self) -> Arg {
                Arg::I64(Some(i64::from(self)))
            }
            fn null() -> Arg {
                Arg::I64(None)
            }
        }
    )*};
}
int_arg!(i64, i32, u32, bool);

impl IntoArg for f64 {
    fn into_arg(self) -> Arg {
        Arg::F64(Some(self))
    }
    fn null() -> Arg {
        Arg::F64(None)
    }
}
impl IntoArg for String {
    fn into_arg(self) -> Arg {
        Arg::Text(Some(self))
    }
    fn null() -> Arg {
        Arg::Text(None)
    }
}
impl IntoArg for &str {
    fn into_arg(self) -> Arg {
        Arg::Text(Some(self.to_owned()))
    }
    fn null() -> Arg {
        Arg::Text(None)
    }
}
impl IntoArg for &String {
    fn into_arg(self) -> Arg {
        Arg::Text(Some(self.clone()))
    }
    fn null() -> Arg {
        Arg::Text(None)
    }
}
impl IntoArg for Vec<u8> {
    fn into_arg(self) -> Arg {
        Arg::Bytes(Some(self))
    }
    fn null() -> Arg {
        Arg::Bytes(None)
    }
}
impl IntoArg for &[u8] {
    fn into_arg(self) -> Arg {
        Arg::Bytes(Some(self.to_vec()))
    }
    fn null() -> Arg {
        Arg::Bytes(None)
    }
}
impl IntoArg for &Vec<u8> {
    fn into_arg(self) -> Arg {
        Arg::Bytes(Some(self.clone()))
    }
    fn null() -> Arg {
        Arg::Bytes(None)
    }
}
impl<T: IntoArg + Clone> IntoArg for &Option<T> {
    fn into_arg(self) -> Arg {
        self.clone().into_arg()
    }
    fn null() -> Arg {
        T::null()
    }
}
impl<T: IntoArg> IntoArg for Option<T> {
    fn into_arg(self) -> Arg {
        match self {
            Some(v) => v.into_arg(),
            None => T::null(),
        }
    }
    fn null() -> Arg {
        T::null()
    }
}

/// A statement and its arguments, in SQLite placeholder syntax (see the module doc).
#[must_use = "a statement does nothing until it is executed or fetched"]
pub struct Query {
    sql: &'static str,
    args: Vec<Arg>,
}

/// A statement to run on `Conn`; `sql` uses `?` / `?N` placeholders.
pub fn query(sql: &'static str) -> Query {
    Query {
        sql,
        args: Vec::new(),
    }
}

/// What an executed statement did.
#[derive(Clone, Copy, Debug)]
pub struct Done {
    rows: u64,
}

impl Done {
    pub fn rows_affected(&self) -> u64 {
        self.rows
    }
}

/// Rewrites SQLite placeholders (`?`, `?N`) into PostgreSQL's (`$N`), leaving string literals,
/// quoted identifiers and comments alone. A bare `?` takes the next number after the highest
/// so far, as SQLite numbers them.
pub fn pg_sql(sql: &str) -> String {
    let mut out = String::with_capacity(sql.len() + 8);
    let mut chars = sql.chars().peekable();
    let mut highest = 0u32;
    while let Some(c) = chars.next() {
        match c {
            '\'' | '"' => {
                out.push(c);
                for d in chars.by_ref() {
                    out.push(d);
                    if d == c {
                        break;
                    }
                }
            }
            '-' if chars.peek() == Some(&'-') => {
                out.push(c);
                for d in chars.by_ref() {
                    out.push(d);
                    if d == '\n' {
                        break;
                    }
                }
            }
            '?' => {
                let mut digits = String::new();
                while let Some(d) = chars.peek().copied().filter(char::is_ascii_digit) {
                    digits.push(d);
                    chars.next();
                }
                let n = if digits.is_empty() {
                    highest + 1
                } else {
                    digits.parse().unwrap_or(u32::MAX)
                };
                highest = highest.max(n);
                out.push('$');
                out.push_str(&n.to_string());
            }
            _ => out.push(c),
        }
    }
    out
}

macro_rules! bind_all {
    ($q:expr, $args:expr) => {{
        let mut q = $q;
        for a in $args {
            q = match a {
                Arg::I64(v) => q.bind(v),
                Arg::F64(v) => q.bind(v),
                Arg::Text(v) => q.bind(v),
                Arg::Bytes(v) => q.bind(v),
            };
        }
        q
    }};
}

/// Runs `$method` of the bound statement on whichever connection `$conn` is, mapping rows with
/// `$wrap`.
macro_rules! run {
    ($self:ident, $conn:ident, $method:ident, |$r:ident| $wrap_sqlite:expr, |$p:ident| $wrap_pg:expr) => {{
        let Query { sql, args } = $self;
        match $conn {
            Conn::SqlitePool(c) => {
                let $r = bind_all!(sqlx::query::<Sqlite>(sql), args)
                    .$method(c)
                    .await?;
                $wrap_sqlite
            }
            Conn::Sqlite(c) => {
                let $r = bind_all!(sqlx::query::<Sqlite>(sql), args)
                    .$method(c)
                    .await?;
                $wrap_sqlite
            }
            Conn::PgPool(c) => {
                let $p = bind_all!(sqlx::query::<Postgres>(AssertSqlSafe(pg_sql(sql))), args)
                    .$method(c)
                    .await?;
                $wrap_pg
            }
            Conn::Postgres(c) => {
                let $p = bind_all!(sqlx::query::<Postgres>(AssertSqlSafe(pg_sql(sql))), args)
                    .$method(c)
                    .await?;
                $wrap_pg
            }
        }
    }};
}

impl Query {
    pub fn bind(mut self, v: impl IntoArg) -> Query {
        self.args.push(v.into_arg());
        self
    }

    pub async fn execute(self, conn: Conn<'_>) -> Result<Done, sqlx::Error> {
        Ok(run!(
            self,
            conn,
            execute,
            |r| Done {
                rows: r.rows_affected()
            },
            |r| Done {
                rows: r.rows_affected()
            }
        ))
    }

    pub async fn fetch_all(self, conn: Conn<'_>) -> Result<Vec<Row>, sqlx::Error> {
        Ok(run!(
            self,
            conn,
            fetch_all,
            |r| r.into_iter().map(Row::Sqlite).collect(),
            |r| r.into_iter().map(Row::Postgres).collect()
        ))
    }

    pub async fn fetch_optional(self, conn: Conn<'_>) -> Result<Option<Row>, sqlx::Error> {
        Ok(run!(
            self,
            conn,
            fetch_optional,
            |r| r.map(Row::Sqlite),
            |r| r.map(Row::Postgres)
        ))
    }

    pub async fn fetch_one(self, conn: Conn<'_>) -> Result<Row, sqlx::Error> {
        Ok(run!(self, conn, fetch_one, |r| Row::Sqlite(r), |r| {
            Row::Postgres(r)
        }))
    }

    /// The first column of the one row.
    pub async fn scalar<T>(self, conn: Conn<'_>) -> Result<T, sqlx::Error>
    where
        T: for<'r> Column<'r>,
    {
        self.fetch_one(conn).await?.try_get(0)
    }

    /// The first column of the row, if there is one.
    pub async fn scalar_optional<T>(self, conn: Conn<'_>) -> Result<Option<T>, sqlx::Error>
    where
        T: for<'r> Column<'r>,
    {
        self.fetch_optional(conn)
            .await?
            .map(|r| r.try_get::<T, _>(0))
            .transpose()
    }

    /// The first column of every row.
    pub async fn scalars<T>(self, conn: Conn<'_>) -> Result<Vec<T>, sqlx::Error>
    where
        T: for<'r> Column<'r>,
    {
        self.fetch_all(conn)
            .await?
            .iter()
            .map(|r| r.try_get::<T, _>(0))
            .collect()
    }
}

/// A type both backends decode (with their own type check).
pub trait Column<'r>: Sized {
    fn from_sqlite(r: &'r SqliteRow, i: ColumnRef<'_>) -> Result<Self, sqlx::Error>;
    fn from_pg(r: &'r PgRow, i: ColumnRef<'_>) -> Result<Self, sqlx::Error>;
}

impl<'r, T> Column<'r> for T
where
    T: Decode<'r, Sqlite> + Type<Sqlite> + Decode<'r, Postgres> + Type<Postgres>,
{
    fn from_sqlite(r: &'r SqliteRow, i: ColumnRef<'_>) -> Result<Self, sqlx::Error> {
        match i {
            ColumnRef::Name(n) => r.try_get(n),
            ColumnRef::Index(n) => r.try_get(n),
        }
    }
    fn from_pg(r: &'r PgRow, i: ColumnRef<'_>) -> Result<Self, sqlx::Error> {
        match i {
            ColumnRef::Name(n) => r.try_get(n),
            ColumnRef::Index(n) => r.try_get(n),
        }
    }
}

/// A column by name or position.
#[derive(Clone, Copy, Debug)]
pub enum ColumnRef<'a> {
    Name(&'a str),
    Index(usize),
}

impl<'a> From<&'a str> for ColumnRef<'a> {
    fn from(n: &'a str) -> Self {
        ColumnRef::Name(n)
    }
}
impl From<usize> for ColumnRef<'_> {
    fn from(n: usize) -> Self {
        ColumnRef::Index(n)
    }
}

/// A result row of either backend.
pub enum Row {
    Sqlite(SqliteRow),
    Postgres(PgRow),
}

impl Row {
    pub fn try_get<'r, 'i, T: Column<'r>, I: Into<ColumnRef<'i>>>(
        &'r self,
        i: I,
    ) -> Result<T, sqlx::Error> {
        match self {
            Row::Sqlite(r) => T::from_sqlite(r, i.into()),
            Row::Postgres(r) => T::from_pg(r, i.into()),
        }
    }

    /// The column decoded as `T`. Panics when the column is missing or of another type: the
    /// statements and the schema are the crate's own, so that is a bug here, not bad input.
    pub fn get<'r, 'i, T: Column<'r>, I: Into<ColumnRef<'i>>>(&'r self, i: I) -> T {
        let i = i.into();
        match self.try_get(i) {
            Ok(v) => v,
            Err(e) => panic!("column {i:?}: {e}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::pg_sql;

    #[test]
    fn placeholders_become_numbered_outside_literals_and_comments() {
        assert_eq!(
            pg_sql("SELECT ? , '?' FROM t WHERE a = ? -- why?\n AND b = \"c?\""),
            "SELECT $1 , '?' FROM t WHERE a = $2 -- why?\n AND b = \"c?\""
        );
        assert_eq!(
            pg_sql("UPDATE t SET a = ?1 WHERE id = ?2 AND (?1 IS NULL OR x = ?12)"),
            "UPDATE t SET a = $1 WHERE id = $2 AND ($1 IS NULL OR x = $12)"
        );
        // SQLite numbers a bare `?` after the highest numbered one.
        assert_eq!(pg_sql("VALUES (?3, ?)"), "VALUES ($3, $4)");
    }
}
