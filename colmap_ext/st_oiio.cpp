#include "colmap_ext/st_oiio.h"
#include "colmap_ext/st_image.h"
#include "core/st_error.h"

#include <OpenImageIO/imageio.h>

#include <cstdlib>
#include <cstring>
#include <exception>
#include <memory>
#include <string>

using namespace OIIO;

namespace {

TypeDesc to_typedesc(int t) {
  switch (t) {
  case ST_PIX_UINT8: return TypeDesc::UINT8;
  case ST_PIX_UINT16: return TypeDesc::UINT16;
  case ST_PIX_HALF: return TypeDesc::HALF;
  default: return TypeDesc::FLOAT;
  }
}

int from_typedesc(TypeDesc t) {
  if (t == TypeDesc::UINT8) return ST_PIX_UINT8;
  if (t == TypeDesc::UINT16) return ST_PIX_UINT16;
  if (t == TypeDesc::HALF) return ST_PIX_HALF;
  if (t == TypeDesc::FLOAT) return ST_PIX_FLOAT;
  return ST_PIX_OTHER;
}

std::string one_line(std::string s) {
  for (char &c : s)
    if (c == '\n' || c == '\r') c = ' ';
  while (!s.empty() && s.back() == ' ') s.pop_back();
  return s.empty() ? std::string("unknown OpenImageIO error") : s;
}

std::unique_ptr<ImageInput> open_input(const char *path, std::string &err) {
  ImageSpec config;
  /* Linear output from libraw; harmless for every other format. */
  config.attribute("raw:ColorSpace", "sRGB-linear");
  /* Keep alpha as stored: by default OpenImageIO premultiplies PNG colour
   * by alpha on read, which would corrupt the colour of every
   * semi-transparent pixel. */
  config.attribute("oiio:UnassociatedAlpha", 1);
  auto in = ImageInput::open(path, &config);
  if (!in) err = one_line(OIIO::geterror());
  return in;
}

void fill_spec(const ImageInput &in, const ImageSpec &s, st_oiio_spec *out) {
  std::memset(out, 0, sizeof *out);
  out->width = s.width;
  out->height = s.height;
  out->channels = s.nchannels;
  /* EXR may mix channel types; s.format is the widest, which we read in. */
  TypeDesc t = s.format;
  int bps = s.get_int_attribute("oiio:BitsPerSample", 0);
  out->type = from_typedesc(t);
  out->bits = bps > 0 ? bps : (int)(t.size() * 8);
  std::snprintf(out->format, sizeof out->format, "%s", in.format_name());
  out->is_raw = std::strcmp(in.format_name(), "raw") == 0;
}

} // namespace

extern "C" int st_oiio_probe(const char *path, st_oiio_spec *spec) {
  try {
    std::string err;
    auto in = open_input(path, err);
    if (!in) return st_error_set(ST_ERR_FORMAT, "%s: cannot read image: %s", path, err.c_str());
    fill_spec(*in, in->spec(), spec);
    in->close();
    return ST_OK;
  } catch (const std::exception &e) {
    return st_error_set(ST_ERR_FORMAT, "%s: cannot read image: %s", path, e.what());
  }
}

extern "C" int st_oiio_read(const char *path, st_oiio_spec *spec, void **data) {
  *data = nullptr;
  try {
    std::string err;
    auto in = open_input(path, err);
    if (!in) return st_error_set(ST_ERR_FORMAT, "%s: cannot read image: %s", path, err.c_str());
    const ImageSpec &s = in->spec();
    fill_spec(*in, s, spec);
    if (s.width <= 0 || s.height <= 0 || s.nchannels <= 0 || s.depth > 1)
      return st_error_set(ST_ERR_FORMAT, "%s: unsupported image geometry %dx%dx%d, %d channels", path, s.width, s.height,
                          s.depth, s.nchannels);
    TypeDesc want = (spec->type == ST_PIX_UINT8 || spec->type == ST_PIX_UINT16) ? to_typedesc(spec->type) : TypeDesc::FLOAT;
    size_t n = (size_t)s.width * (size_t)s.height * (size_t)s.nchannels;
    if ((size_t)s.width > SIZE_MAX / (size_t)s.height / (size_t)s.nchannels / 4)
      return st_error_set(ST_ERR_NOMEM, "%s: image too large", path);
    void *buf = std::malloc(n * want.size());
    if (!buf) return st_error_set(ST_ERR_NOMEM, "%s: out of memory for %dx%d image", path, s.width, s.height);
    if (!in->read_image(0, 0, 0, s.nchannels, want, buf)) {
      std::string e = one_line(in->geterror());
      std::free(buf);
      return st_error_set(ST_ERR_FORMAT, "%s: corrupt or truncated image: %s", path, e.c_str());
    }
    /* Some decoders (libjpeg, libpng) report damage as a warning only. */
    if (in->has_error()) {
      std::string e = one_line(in->geterror());
      std::free(buf);
      return st_error_set(ST_ERR_FORMAT, "%s: corrupt or truncated image: %s", path, e.c_str());
    }
    in->close();
    *data = buf;
    return ST_OK;
  } catch (const std::exception &e) {
    std::free(*data);
    *data = nullptr;
    return st_error_set(ST_ERR_FORMAT, "%s: cannot read image: %s", path, e.what());
  }
}

extern "C" int st_oiio_write(const char *path, int64_t w, int64_t h, int channels, int in_type, int file_type,
                             const void *data) {
  try {
    auto out = ImageOutput::create(path);
    if (!out) return st_error_set(ST_ERR_IO, "%s: no image writer for this extension: %s", path, one_line(OIIO::geterror()).c_str());
    ImageSpec spec((int)w, (int)h, channels, to_typedesc(file_type));
    if (channels == 1) spec.channelnames.assign(1, "Y");
    /* Our data is never premultiplied; without this PNG output divides colour by alpha. */
    spec.attribute("oiio:UnassociatedAlpha", 1);
    if (std::strcmp(out->format_name(), "openexr") == 0) spec.attribute("compression", "zip");
    if (std::strcmp(out->format_name(), "tiff") == 0) spec.attribute("compression", "zip");
    if (!out->open(path, spec)) return st_error_set(ST_ERR_IO, "%s: cannot write image: %s", path, one_line(out->geterror()).c_str());
    bool ok = out->write_image(to_typedesc(in_type), data);
    std::string e = ok ? std::string() : one_line(out->geterror());
    if (!out->close() && ok) {
      ok = false;
      e = one_line(out->geterror());
    }
    if (!ok) return st_error_set(ST_ERR_IO, "%s: cannot write image: %s", path, e.c_str());
    return ST_OK;
  } catch (const std::exception &e) {
    return st_error_set(ST_ERR_IO, "%s: cannot write image: %s", path, e.what());
  }
}
