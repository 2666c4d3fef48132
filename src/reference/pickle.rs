//! A Python pickle reader (protocols 0–5) that builds a plain value tree and
//! never runs anything: classes stay names, constructor calls stay calls.
//! The reference's checkpoints (`torch.save`'s `data.pkl`) and its resampling
//! pickle (numpy arrays, scipy COO matrices, `psbody.mesh` meshes) are read
//! by interpreting that tree (`model::reference`).

use std::collections::HashMap;

/// One unpickled value.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    /// `None`.
    None,
    /// `True` / `False`.
    Bool(bool),
    /// An integer that fits 64 bits.
    Int(i64),
    /// An integer too wide for i64, little-endian two's complement bytes.
    BigInt(Vec<u8>),
    /// A float.
    Float(f64),
    /// A text string.
    Str(String),
    /// A bytes object.
    Bytes(Vec<u8>),
    /// A tuple.
    Tuple(Vec<Value>),
    /// A list (sets too).
    List(Vec<Value>),
    /// A dict, in insertion order.
    Dict(Vec<(Value, Value)>),
    /// A module attribute (`GLOBAL` / `STACK_GLOBAL`): a class or function.
    Global {
        /// Module path.
        module: String,
        /// Attribute name.
        name: String,
    },
    /// `callable(*args)` (`REDUCE`, `NEWOBJ`), not performed.
    Call {
        /// What would be called.
        callable: Box<Value>,
        /// Its argument tuple.
        args: Box<Value>,
    },
    /// `object.__setstate__(state)` (`BUILD`), not performed.
    Build {
        /// The object.
        object: Box<Value>,
        /// Its state.
        state: Box<Value>,
    },
    /// A reference resolved by the file's container (`PERSID`, `BINPERSID`).
    Persistent(Box<Value>),
}

impl Value {
    /// `Some((module, name))` when this is a global.
    pub fn global(&self) -> Option<(&str, &str)> {
        match self {
            Value::Global { module, name } => Some((module, name)),
            _ => None,
        }
    }

    /// The value under string key `key` of a dict.
    pub fn get(&self, key: &str) -> Option<&Value> {
        match self {
            Value::Dict(items) => items
                .iter()
                .find(|(k, _)| matches!(k, Value::Str(s) if s == key))
                .map(|(_, v)| v),
            _ => None,
        }
    }

    /// The elements of a tuple or list.
    pub fn items(&self) -> Option<&[Value]> {
        match self {
            Value::Tuple(items) | Value::List(items) => Some(items),
            _ => None,
        }
    }

    /// An integer (or bool).
    pub fn as_int(&self) -> Option<i64> {
        match self {
            Value::Int(i) => Some(*i),
            Value::Bool(b) => Some(*b as i64),
            _ => None,
        }
    }

    /// A text string.
    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::Str(s) => Some(s),
            _ => None,
        }
    }

    /// Bytes, including the protocol-2 form `_codecs.encode(text, 'latin1')`
    /// that Python 3 writes for bytes objects.
    pub fn as_bytes(&self) -> Option<std::borrow::Cow<'_, [u8]>> {
        match self {
            Value::Bytes(b) => Some(b.as_slice().into()),
            Value::Call { callable, args } if callable.global() == Some(("_codecs", "encode")) => {
                let text = args.items()?.first()?.as_str()?;
                text.chars()
                    .map(|c| u8::try_from(c as u32).ok())
                    .collect::<Option<Vec<u8>>>()
                    .map(Into::into)
            }
            _ => None,
        }
    }
}

/// Why a pickle cannot be read.
#[derive(Debug, thiserror::Error)]
#[error("pickle byte {offset}: {problem}")]
pub struct PickleError {
    /// Position of the opcode that failed.
    pub offset: usize,
    /// What is wrong.
    pub problem: String,
}

/// Unpickles `bytes` (one pickle, up to its `STOP`).
pub fn read(bytes: &[u8]) -> Result<Value, PickleError> {
    Machine {
        bytes,
        at: 0,
        stack: Vec::new(),
        marks: Vec::new(),
        memo: HashMap::new(),
    }
    .run()
}

struct Machine<'a> {
    bytes: &'a [u8],
    at: usize,
    stack: Vec<Value>,
    /// Stack lengths at each `MARK`.
    marks: Vec<usize>,
    memo: HashMap<u64, Value>,
}

type Step<T> = Result<T, String>;

impl Machine<'_> {
    fn run(mut self) -> Result<Value, PickleError> {
        loop {
            let offset = self.at;
            match self.step() {
                Ok(Some(value)) => return Ok(value),
                Ok(None) => {}
                Err(problem) => return Err(PickleError { offset, problem }),
            }
        }
    }

    fn take(&mut self, n: usize) -> Step<&[u8]> {
        let end = self.at.checked_add(n).filter(|&e| e <= self.bytes.len());
        let end = end.ok_or("truncated pickle")?;
        let out = &self.bytes[self.at..end];
        self.at = end;
        Ok(out)
    }

    fn uint(&mut self, n: usize) -> Step<u64> {
        let mut raw = [0u8; 8];
        raw[..n].copy_from_slice(self.take(n)?);
        Ok(u64::from_le_bytes(raw))
    }

    fn size(&mut self, n: usize) -> Step<usize> {
        usize::try_from(self.uint(n)?).map_err(|_| "length too large".into())
    }

    fn line(&mut self) -> Step<String> {
        let rest = &self.bytes[self.at..];
        let end = rest
            .iter()
            .position(|&b| b == b'\n')
            .ok_or("unterminated line")?;
        let text = String::from_utf8_lossy(&rest[..end]).into_owned();
        self.at += end + 1;
        Ok(text)
    }

    fn text(&mut self, n: usize) -> Step<Value> {
        let raw = self.take(n)?;
        String::from_utf8(raw.to_vec())
            .map(Value::Str)
            .map_err(|_| "string is not UTF-8".into())
    }

    fn pop(&mut self) -> Step<Value> {
        if self.marks.last().is_some_and(|&m| m >= self.stack.len()) {
            return Err("pop below a mark".into());
        }
        self.stack.pop().ok_or_else(|| "stack underflow".into())
    }

    fn top(&mut self) -> Step<&mut Value> {
        self.stack
            .last_mut()
            .ok_or_else(|| "stack underflow".into())
    }

    /// The values pushed since the last `MARK`, which is removed.
    fn pop_mark(&mut self) -> Step<Vec<Value>> {
        let mark = self.marks.pop().ok_or("no mark")?;
        if mark > self.stack.len() {
            return Err("mark above the stack".into());
        }
        Ok(self.stack.split_off(mark))
    }

    fn memo_get(&self, key: u64) -> Step<Value> {
        self.memo
            .get(&key)
            .cloned()
            .ok_or_else(|| format!("memo {key} missing"))
    }

    fn step(&mut self) -> Step<Option<Value>> {
        let op = self.take(1)?[0];
        match op {
            0x80 => {
                self.take(1)?; // PROTO
            }
            0x95 => {
                self.take(8)?; // FRAME
            }
            b'.' => return self.pop().map(Some),
            b'(' => self.marks.push(self.stack.len()),
            b'0' => {
                self.pop()?;
            }
            b'1' => {
                self.pop_mark()?;
            }
            b'2' => {
                let top = self.top()?.clone();
                self.stack.push(top);
            }
            b'N' => self.stack.push(Value::None),
            0x88 => self.stack.push(Value::Bool(true)),
            0x89 => self.stack.push(Value::Bool(false)),
            b'I' => {
                let line = self.line()?;
                let value = match line.as_str() {
                    "00" => Value::Bool(false),
                    "01" => Value::Bool(true),
                    text => Value::Int(text.parse().map_err(|_| format!("bad INT {text}"))?),
                };
                self.stack.push(value);
            }
            b'L' => {
                let line = self.line()?;
                let text = line.trim_end_matches('L');
                let value = text.parse().map_err(|_| format!("bad LONG {text}"))?;
                self.stack.push(Value::Int(value));
            }
            b'J' => {
                let v = self.uint(4)? as u32 as i32;
                self.stack.push(Value::Int(v as i64));
            }
            b'K' => {
                let v = self.uint(1)?;
                self.stack.push(Value::Int(v as i64));
            }
            b'M' => {
                let v = self.uint(2)?;
                self.stack.push(Value::Int(v as i64));
            }
            0x8a | 0x8b => {
                let n = if op == 0x8a {
                    self.size(1)?
                } else {
                    self.size(4)?
                };
                let raw = self.take(n)?.to_vec();
                self.stack.push(long_value(raw));
            }
            b'F' => {
                let line = self.line()?;
                let v = line.parse().map_err(|_| format!("bad FLOAT {line}"))?;
                self.stack.push(Value::Float(v));
            }
            b'G' => {
                let raw: [u8; 8] = self.take(8)?.try_into().map_err(|_| "short float")?;
                self.stack.push(Value::Float(f64::from_be_bytes(raw)));
            }
            b'X' => {
                let n = self.size(4)?;
                let v = self.text(n)?;
                self.stack.push(v);
            }
            0x8c => {
                let n = self.size(1)?;
                let v = self.text(n)?;
                self.stack.push(v);
            }
            0x8d => {
                let n = self.size(8)?;
                let v = self.text(n)?;
                self.stack.push(v);
            }
            b'V' => {
                let line = self.line()?;
                self.stack.push(Value::Str(line));
            }
            b'S' => {
                let line = self.line()?;
                let text = line.trim_matches(|c| c == '\'' || c == '"').to_string();
                self.stack.push(Value::Bytes(text.into_bytes()));
            }
            b'T' | b'B' | b'U' | b'C' | 0x8e | 0x96 => {
                let n = match op {
                    b'T' | b'B' => self.size(4)?,
                    b'U' | b'C' => self.size(1)?,
                    _ => self.size(8)?,
                };
                let raw = self.take(n)?.to_vec();
                self.stack.push(Value::Bytes(raw));
            }
            b')' => self.stack.push(Value::Tuple(Vec::new())),
            b't' => {
                let items = self.pop_mark()?;
                self.stack.push(Value::Tuple(items));
            }
            0x85..=0x87 => {
                let n = (op - 0x84) as usize;
                let mut items = Vec::with_capacity(n);
                for _ in 0..n {
                    items.push(self.pop()?);
                }
                items.reverse();
                self.stack.push(Value::Tuple(items));
            }
            b']' => self.stack.push(Value::List(Vec::new())),
            b'l' => {
                let items = self.pop_mark()?;
                self.stack.push(Value::List(items));
            }
            b'a' => {
                let item = self.pop()?;
                self.append(vec![item])?;
            }
            b'e' => {
                let items = self.pop_mark()?;
                self.append(items)?;
            }
            b'}' => self.stack.push(Value::Dict(Vec::new())),
            b'd' => {
                let items = self.pop_mark()?;
                let pairs = pairs(items)?;
                self.stack.push(Value::Dict(pairs));
            }
            b's' => {
                let value = self.pop()?;
                let key = self.pop()?;
                self.set_items(vec![(key, value)])?;
            }
            b'u' => {
                let items = self.pop_mark()?;
                let pairs = pairs(items)?;
                self.set_items(pairs)?;
            }
            0x8f => self.stack.push(Value::List(Vec::new())), // EMPTY_SET
            0x90 => {
                let items = self.pop_mark()?;
                self.append(items)?; // ADDITEMS
            }
            0x91 => {
                let items = self.pop_mark()?;
                self.stack.push(Value::List(items)); // FROZENSET
            }
            b'c' => {
                let module = self.line()?;
                let name = self.line()?;
                self.stack.push(Value::Global { module, name });
            }
            0x93 => {
                let name = self.pop()?;
                let module = self.pop()?;
                match (module, name) {
                    (Value::Str(module), Value::Str(name)) => {
                        self.stack.push(Value::Global { module, name })
                    }
                    _ => return Err("STACK_GLOBAL needs two strings".into()),
                }
            }
            b'R' | 0x81 => {
                let args = self.pop()?;
                let callable = self.pop()?;
                self.stack.push(call(callable, args));
            }
            0x92 => {
                let _kwargs = self.pop()?;
                let args = self.pop()?;
                let callable = self.pop()?;
                self.stack.push(call(callable, args)); // NEWOBJ_EX
            }
            b'b' => {
                let state = self.pop()?;
                let object = self.pop()?;
                self.stack.push(build(object, state));
            }
            b'P' => {
                let id = self.line()?;
                self.stack.push(Value::Persistent(Box::new(Value::Str(id))));
            }
            b'Q' => {
                let id = self.pop()?;
                self.stack.push(Value::Persistent(Box::new(id)));
            }
            b'p' => {
                let key = self.line()?.parse().map_err(|_| "bad PUT")?;
                let top = self.top()?.clone();
                self.memo.insert(key, top);
            }
            b'q' | b'r' => {
                let key = if op == b'q' {
                    self.uint(1)?
                } else {
                    self.uint(4)?
                };
                let top = self.top()?.clone();
                self.memo.insert(key, top);
            }
            0x94 => {
                let key = self.memo.len() as u64;
                let top = self.top()?.clone();
                self.memo.insert(key, top);
            }
            b'g' => {
                let key = self.line()?.parse().map_err(|_| "bad GET")?;
                let value = self.memo_get(key)?;
                self.stack.push(value);
            }
            b'h' | b'j' => {
                let key = if op == b'h' {
                    self.uint(1)?
                } else {
                    self.uint(4)?
                };
                let value = self.memo_get(key)?;
                self.stack.push(value);
            }
            other => return Err(format!("unsupported opcode 0x{other:02x}")),
        }
        Ok(None)
    }

    fn append(&mut self, items: Vec<Value>) -> Step<()> {
        match self.top()? {
            Value::List(list) => {
                list.extend(items);
                Ok(())
            }
            _ => Err("APPEND to a non-list".into()),
        }
    }

    /// `SETITEM(S)` on a dict, or on an object that a dict class (such as
    /// `collections.OrderedDict`) constructs.
    fn set_items(&mut self, pairs: Vec<(Value, Value)>) -> Step<()> {
        match self.top()? {
            Value::Dict(dict) => {
                dict.extend(pairs);
                Ok(())
            }
            _ => Err("SETITEM on a non-dict".into()),
        }
    }
}

fn pairs(items: Vec<Value>) -> Step<Vec<(Value, Value)>> {
    if !items.len().is_multiple_of(2) {
        return Err("odd number of dict items".into());
    }
    let mut out = Vec::with_capacity(items.len() / 2);
    let mut items = items.into_iter();
    while let (Some(k), Some(v)) = (items.next(), items.next()) {
        out.push((k, v));
    }
    Ok(out)
}

/// Dict subclasses built empty are dicts here (their items follow).
fn call(callable: Value, args: Value) -> Value {
    let empty = args.items().is_some_and(|a| a.is_empty());
    match callable.global() {
        Some(("collections", "OrderedDict")) if empty => Value::Dict(Vec::new()),
        _ => Value::Call {
            callable: Box::new(callable),
            args: Box::new(args),
        },
    }
}

/// A dict keeps its items when given attribute state (an `OrderedDict`'s
/// `_metadata`); anything else records the state.
fn build(object: Value, state: Value) -> Value {
    match object {
        Value::Dict(items) => Value::Dict(items),
        object => Value::Build {
            object: Box::new(object),
            state: Box::new(state),
        },
    }
}

/// `LONG1` / `LONG4` payload: little-endian two's complement.
fn long_value(raw: Vec<u8>) -> Value {
    if raw.len() <= 8 {
        let negative = raw.last().is_some_and(|&b| b & 0x80 != 0);
        let mut full = [if negative { 0xff } else { 0 }; 8];
        full[..raw.len()].copy_from_slice(&raw);
        Value::Int(i64::from_le_bytes(full))
    } else {
        Value::BigInt(raw)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `pickle.dumps({'a': [1, -2, 3.5], 'b': (True, None)}, protocol=2)`.
    #[test]
    fn reads_protocol_2_containers() {
        let bytes = b"\x80\x02}q\x00(X\x01\x00\x00\x00aq\x01]q\x02(K\x01J\xfe\xff\xff\xffG@\x0c\x00\x00\x00\x00\x00\x00eX\x01\x00\x00\x00bq\x03\x88N\x86q\x04u.";
        let value = read(bytes).unwrap();
        assert_eq!(
            value.get("a"),
            Some(&Value::List(vec![
                Value::Int(1),
                Value::Int(-2),
                Value::Float(3.5)
            ]))
        );
        assert_eq!(
            value.get("b"),
            Some(&Value::Tuple(vec![Value::Bool(true), Value::None]))
        );
    }

    /// `pickle.dumps([b'xy', 'é', 2**70, collections.OrderedDict(k=1)], protocol=4)`.
    #[test]
    fn reads_protocol_4_frames_bytes_longs_and_globals() {
        let bytes = b"\x80\x04\x95B\x00\x00\x00\x00\x00\x00\x00]\x94(C\x02xy\x94\x8c\x02\xc3\xa9\x94\x8a\t\x00\x00\x00\x00\x00\x00\x00\x00@\x8c\x0bcollections\x94\x8c\x0bOrderedDict\x94\x93\x94)R\x94\x8c\x01k\x94K\x01se.";
        let value = read(bytes).unwrap();
        let items = value.items().unwrap();
        assert_eq!(items[0], Value::Bytes(b"xy".to_vec()));
        assert_eq!(items[1], Value::Str("é".into()));
        assert!(matches!(items[2], Value::BigInt(_)));
        assert_eq!(items[3].get("k"), Some(&Value::Int(1)));
    }

    #[test]
    fn truncated_input_is_an_error_not_a_panic() {
        let bytes = b"\x80\x02}q\x00(X\x05\x00\x00\x00ab";
        let error = read(bytes).unwrap_err();
        assert!(error.problem.contains("truncated"), "{error}");
        assert!(read(b"").is_err());
        assert!(read(b"\x80\x02\xff").is_err());
    }
}
